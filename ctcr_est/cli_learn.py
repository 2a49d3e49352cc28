"""``ctcr-est train | evaluate | adapt``: thin shells over :mod:`ctcr_est.experiments`.

Register them in :data:`ctcr_est.cli._COMMANDS` with :func:`add_train`, :func:`add_evaluate` and
:func:`add_adapt`. Each ``_run_*`` returns an exit code (0 ok, 1 a data or solver failure);
bad input raises :class:`~ctcr_est.errors.CtcrError` subclasses, which ``cli.main`` maps to
exit codes 1 and 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from .cli_common import format_table
from .errors import ConfigurationError

__all__ = ["add_adapt", "add_evaluate", "add_train"]

EXIT_OK = 0


def _progress(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "progress", sys.stderr.isatty()))


# ---------------------------------------------------------------------------------- train
def add_train(sub: argparse._SubParsersAction) -> None:
    """Add ``train``: fit a DDCA or MLP on datasets (or on a training TOML) and save it."""
    p = sub.add_parser(
        "train",
        help="train a DDCA cascade or the MLP baseline",
        description="Train on dataset folders (ctcr-est generate) or on the datasets a training "
        "TOML names (generated on demand), write the checkpoint (.safetensors) and its resolved "
        "configuration next to it (<out>.config.json). With --transfer the datasets are the "
        "paper's peak-count transfer d1 d2 ... in the order given.",
    )
    p.add_argument(
        "--dataset",
        action="append",
        default=[],
        metavar="DIR",
        help="dataset folder; repeatable (in order)",
    )
    p.add_argument("--model", choices=("ddca", "mlp"), default=None, help="default ddca")
    p.add_argument(
        "--transfer",
        action="store_true",
        help="datasets are a peak-count transfer (DDCA default mode: transfer)",
    )
    p.add_argument(
        "--mode",
        choices=("single", "transfer", "transfer_opt"),
        default=None,
        help="DDCA protocol (default: single for one dataset, transfer with "
        "--transfer, else transfer_opt)",
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="TOML",
        help="training TOML (configs/training/*.toml): datasets, options, output",
    )
    p.add_argument(
        "--encoding",
        choices=("raw", "invariant", "deflection", "response"),
        default=None,
        help="input encoding (default raw, the paper's; response is our best, docs/results.md)",
    )
    p.add_argument(
        "--linear-cascade",
        action="store_true",
        help="DDCA: start with a closed-form linear cascade (our recipe)",
    )
    p.add_argument(
        "--cumulative",
        action="store_true",
        help="DDCA transfer modes: each dataset's cascades on the union of the datasets so far",
    )
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default=None)
    p.add_argument(
        "--out", default=None, metavar="CKPT", help="checkpoint path (required without --config)"
    )
    p.set_defaults(func=_run_train, outputs=_train_outputs, interrupted=_train_interrupted)


def _train_outputs(args: argparse.Namespace) -> list[tuple[str, str | None, str]]:
    """The checkpoint (its ``.config.json`` goes beside it) and, from a training TOML, the
    dataset cache ``data_dir``."""
    if args.config is None:
        return [("--out", args.out, "file")]
    from .experiments import load_train_config

    cfg = load_train_config(args.config)
    out = ("--out", args.out, "file") if args.out else (f"out of {args.config}", cfg.out, "file")
    return [out, (f"data_dir of {args.config}", cfg.data_dir, "cache")]


def _train_interrupted(args: argparse.Namespace) -> str:
    """What an interrupted ``train`` kept: no checkpoint (training does not resume), but the
    datasets a training TOML generates into its ``data_dir``."""
    data_dir = None
    if args.config is not None:
        from .experiments import load_train_config

        data_dir = load_train_config(args.config).data_dir
    if data_dir is not None and Path(data_dir).is_dir():
        return (
            f"no checkpoint written; the datasets generated so far are kept in {data_dir} "
            "(run the same command again: it reuses them, then trains from the start)"
        )
    return "no checkpoint written (training does not resume); run the command again to start over"


def _run_train(args: argparse.Namespace) -> int:
    """Run ``ctcr-est train``: from a training TOML (``--config``, options override it) or on
    ``--dataset`` folders, then print a summary of the trained model."""
    from .experiments import load_train_config, train_from_config

    progress = _progress(args)
    if args.config is not None:
        cfg = load_train_config(args.config)
        overrides = _train_overrides(args, cfg)
        if args.dataset:
            raise ConfigurationError(
                "--dataset and --config: the config names its datasets; give one or the other"
            )
        res = train_from_config(cfg, overrides=overrides, progress=progress)
    else:
        res = _train_on_datasets(args, progress)
    print(format_table(_train_rows(res)))
    return EXIT_OK


def _train_overrides(args: argparse.Namespace, cfg: Any) -> dict[str, object]:
    """The options given on the command line that override the training TOML ``cfg``."""
    overrides: dict[str, object] = {}
    for key in ("out", "mode", "model", "encoding", "device"):
        value = getattr(args, key)
        if value is not None:
            overrides[key] = value
    if args.linear_cascade:
        overrides["linear_cascade"] = True
    if args.cumulative:
        overrides["cumulative"] = True
    if args.transfer and args.mode is None and cfg.model == "ddca":
        overrides["mode"] = "transfer"
    return overrides


def _train_on_datasets(args: argparse.Namespace, progress: bool) -> Any:
    """Train on the ``--dataset`` folders (in order) and save to ``--out``."""
    from learn import NetworkOptions, TrainingOptions

    from .experiments import train_model

    if not args.dataset:
        raise ConfigurationError("--dataset: give at least one dataset folder (or --config)")
    if args.out is None:
        raise ConfigurationError("--out: a checkpoint path is required without --config")
    network = NetworkOptions(
        encoding=args.encoding or "raw", linear_cascade=bool(args.linear_cascade)
    )
    training = TrainingOptions(device=args.device or "cpu", progress=progress)
    return train_model(
        args.dataset,
        model=args.model or "ddca",
        mode=args.mode,
        transfer=args.transfer,
        network=network,
        training=training,
        out=args.out,
        cumulative=bool(args.cumulative),
    )


def _train_rows(res: Any) -> list[tuple[str, str]]:
    """Console summary of a training result: the model, its kept validation and test errors,
    the uncertainty head and kinematics table when it has them, time and files."""
    m = res.model
    rows = [
        (
            "model",
            f"{m.kind}, {m.n_cascades} {'cascades' if m.kind == 'ddca' else 'layers'}, "
            f"hidden {m.network.hidden}, {m.network.encoding} encoding",
        ),
        ("robot", f"{m.robot.name} ({m.robot.hash})"),
    ]
    for h in m.history:
        if h.get("kept"):
            rows.append(
                (
                    f"  {h.get('dataset_name') or 'network'}",
                    f"validation error {h['val_error']:.4f} N/m",
                )
            )
    for t in res.test_errors:
        rows.append((f"test {t['name']}", f"{t['error']:.4f} ± {t['sem']:.4f} N/m (n = {t['n']})"))
    info = getattr(m, "uncertainty_info", None)
    if m.uncertainty is not None and info:
        rows.append((
            "uncertainty head",
            f"scale {info['scale']:.3g}; on {info['n_calibration']} calibration samples "
            f"+-1 sigma holds {100 * info['coverage_1sigma']:.1f} %, +-2 sigma "
            f"{100 * info['coverage_2sigma']:.1f} %",
        ))  # fmt: skip
    if m.kinematics_table is not None:
        t_meta = m.kinematics_table.to_meta()
        rows.append((
            "kinematics table",
            f"{'x'.join(str(v) for v in t_meta['shape'][:3])} nodes, "
            f"{100 * t_meta['trusted_fraction']:.1f} % of the cells within "
            f"{t_meta['tolerance_mm']:g} mm",
        ))  # fmt: skip
    rows += [
        ("time (s)", f"{res.elapsed_s:.1f} (wall, data generation included)"),
        ("checkpoint", str(res.checkpoint)),
        ("configuration", str(res.config_file)),
    ]
    return rows


# ---------------------------------------------------------------------------------- evaluate
def add_evaluate(sub: argparse._SubParsersAction) -> None:
    """Add ``evaluate``: regenerate one of the paper's tables with its protocol."""
    p = sub.add_parser(
        "evaluate",
        help="regenerate the seed paper's tables (II, III, 7 peaks) and the encodings table",
        description="Generate the datasets (1000 samples each by default, cached in --data), "
        "train with the paper's protocol (60/40 train/test split) and print the table as "
        "markdown with the paper's figures beside ours.",
    )
    p.add_argument("--table", required=True, choices=("2", "3", "peaks7", "encodings", "scale"))
    p.add_argument(
        "--scenarios",
        default=None,
        metavar="S1,S2",
        help="Table III / scale: scenarios to run (default scenario1,scenario2,scenario3)",
    )
    p.add_argument(
        "--peaks",
        default=None,
        metavar="N1,N2",
        help="Table III / scale: peak counts (default 1,2,3)",
    )
    p.add_argument(
        "--encodings",
        default=None,
        metavar="E1,E2",
        help="Table III / 7 peaks: input encodings, one row group each (default deflection,raw)",
    )
    p.add_argument(
        "--hybrid",
        action="store_true",
        help="Table III: add the hybrid row (DDCA-transfer-opt as prior, then Ipopt)",
    )
    p.add_argument(
        "--save-models",
        default=None,
        metavar="DIR",
        help="Table III / scale: keep every cell's model as DIR/{scenario}_N{n}_{row}.safetensors",
    )
    p.add_argument(
        "--sizes",
        default=None,
        metavar="N1,N2",
        help="scale: samples per dataset (default 1000,5000,20000)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="marker noise standard deviation (m), e.g. 0.0001 (default 0)",
    )
    p.add_argument("--n", type=int, default=1000, help="samples per dataset (default 1000)")
    p.add_argument("--workers", type=int, default=2, help="generation processes (default 2)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument(
        "--data",
        default=None,
        metavar="DIR",
        help="cache of generated datasets (reused between runs)",
    )
    p.add_argument("--out", default=None, metavar="MD", help="also write the markdown here")
    p.add_argument("--plots", default=None, metavar="DIR", help="also write PNG figures here")
    p.set_defaults(
        func=_run_evaluate,
        outputs=lambda args: [
            ("--out", args.out, "file"),  # and its .json beside it
            ("--plots", args.plots, "figures"),
            ("--save-models", args.save_models, "folder"),
            ("--data", args.data, "cache"),
        ],
        interrupted=_evaluate_interrupted,
    )


def _evaluate_interrupted(args: argparse.Namespace) -> str:
    """What an interrupted ``evaluate`` kept: the dataset cache ``--data`` and the models of
    the finished cells in ``--save-models``."""
    kept = []
    if args.data is not None and Path(args.data).is_dir():
        kept.append(f"the datasets generated so far are kept in {args.data}")
    if args.save_models is not None and Path(args.save_models).is_dir():
        n = len(list(Path(args.save_models).rglob("*.safetensors")))
        kept.append(f"{n} finished models are in {args.save_models}")
    if not kept:
        return (
            "nothing was kept (give --data DIR to keep the generated datasets, so that a rerun "
            "reuses them); run the command again to start over"
        )
    return "; ".join(kept) + "; run the same command again to reuse the datasets"


def _run_evaluate(args: argparse.Namespace) -> int:
    import json

    from ._io import atomic_write_text
    from .experiments import default_training, run_table

    if args.threads < 1:
        raise ConfigurationError(f"--threads must be >= 1, got {args.threads}")

    def names(value: str | None, option: str) -> tuple[str, ...] | None:
        if value is None:
            return None
        items = tuple(v.strip() for v in value.split(",") if v.strip())
        if not items:
            raise ConfigurationError(f"{option}: give at least one value, got {value!r}")
        return items

    def counts(value: str | None, option: str) -> tuple[int, ...] | None:
        items = names(value, option)
        if items is None:
            return None
        try:
            return tuple(int(v) for v in items)
        except ValueError as err:
            raise ConfigurationError(f"{option}: integers expected, got {value!r}") from err

    encodings = names(args.encodings, "--encodings")
    from learn import ENCODINGS

    for enc in encodings or ():
        if enc not in ENCODINGS:
            raise ConfigurationError(f"--encodings: {enc!r} is not one of {list(ENCODINGS)}")
    table = run_table(
        args.table,
        noise=args.noise,
        n=args.n,
        workers=args.workers,
        data_dir=args.data,
        training=dataclasses.replace(default_training(), num_threads=args.threads),
        progress=_progress(args),
        scenarios=names(args.scenarios, "--scenarios"),
        peaks=counts(args.peaks, "--peaks"),
        encodings=encodings,
        hybrid=True if args.hybrid else None,
        save_models=args.save_models,
        sizes=counts(args.sizes, "--sizes"),
    )
    md = table.to_markdown()
    print(md, end="")
    if args.out is not None:
        out = Path(args.out)
        atomic_write_text(out, md)
        atomic_write_text(out.with_suffix(".json"), json.dumps(table.to_dict(), indent=1))
        print(f"written to {out} (and {out.with_suffix('.json').name})", file=sys.stderr)
    if args.plots is not None:
        from .experiments import plot_result_table

        for path in plot_result_table(table, args.plots):
            print(f"figure: {path}", file=sys.stderr)
    return EXIT_OK


# ---------------------------------------------------------------------------------- adapt
def add_adapt(sub: argparse._SubParsersAction) -> None:
    """Add ``adapt``: one more cascade trained on a small recorded set."""
    p = sub.add_parser(
        "adapt",
        help="adapt a DDCA checkpoint to recorded data (one more cascade)",
        description="Read a recorded .npz (markers (n,K,3) m, q (n,2m), forces (n,J,2) body or "
        "(n,J,3) world N, s_forces (n,J) m), turn each point force into the Gaussian of the same "
        "resultant, train one more cascade on --fraction of the samples with the earlier "
        "cascades frozen, report the error on the rest before and after, and save.",
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT")
    p.add_argument("--recorded", required=True, metavar="FILE")
    p.add_argument("--out", required=True, metavar="CKPT2")
    p.add_argument(
        "--fraction",
        type=float,
        default=0.4,
        help="share of the samples used to adapt (default 0.4, the seed's)",
    )
    p.add_argument(
        "--c",
        type=float,
        default=None,
        help="Gaussian concentration (1/m^2; default: the checkpoint scenario's)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mode", choices=("transfer", "transfer_opt"), default="transfer")
    p.set_defaults(
        func=_run_adapt,
        outputs=lambda args: [("--out", args.out, "file")],
        interrupted=lambda args: "no checkpoint written; run the command again to start over",
    )


def _run_adapt(args: argparse.Namespace) -> int:
    from learn import TrainingOptions

    from .experiments import adapt_checkpoint

    training = TrainingOptions(seed=args.seed, progress=_progress(args))
    res = adapt_checkpoint(
        args.checkpoint,
        args.recorded,
        out=args.out,
        fraction=args.fraction,
        seed=args.seed,
        c=args.c,
        training=training,
        mode=args.mode,
    )

    def fmt(v: float | None, s: float | None) -> str:
        return "-" if v is None else f"{v:.4f} ± {s:.4f} N/m"

    print(
        format_table(
            [
                ("samples", f"{res.n_adapt} to adapt, {res.n_test} held out"),
                ("held-out error before", fmt(res.error_before, res.sem_before)),
                ("held-out error after", fmt(res.error_after, res.sem_after)),
                ("cascades", str(res.model.n_cascades)),
                ("checkpoint", str(res.checkpoint)),
            ]
        )
    )
    return EXIT_OK
