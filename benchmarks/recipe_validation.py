"""The learned estimator's recipe, side by side, on validation data (never a table's test split).

Datasets: scenario k with N peaks from seed 90000 + 1000 k + N (the paper tables use
1000 k + N), ``--n`` samples each, split 60/40 as in Table III; the cell for N peaks trains on
the 1..N-peak training splits (DDCA-transfer-opt) and is tested on the N-peak test split.
Recipes, each a row:

* ``deflection, paper protocol``: the deflection encoding, each dataset's cascades on that
  dataset alone, ReLU cascades only;
* ``deflection, cumulative``: the cascades of dataset k on datasets 1..k;
* ``deflection + linear``: a closed-form linear first cascade in front;
* ``response + linear``: the headline, the linear-response features added.

Prints the profile error (N/m) per scenario and N, and the ratio to the paper's figure. Run:
``python benchmarks/recipe_validation.py [--scenarios scenario1,scenario2,scenario3]
[--noise 0.0001] [--n 1000] [--data DIR]`` (about 5 minutes noise-free on one core).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import ctcr_est as ce  # noqa: E402
from ctcr_est import experiments as ex  # noqa: E402
from learn import NetworkOptions, train_ddca  # noqa: E402

RECIPES = {
    "deflection, paper protocol": ("deflection", False, False),
    "deflection, cumulative": ("deflection", False, True),
    "deflection + linear": ("deflection", True, True),
    "response + linear": ("response", True, True),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenarios", default="scenario1,scenario2,scenario3")
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--data", default=None, help="dataset cache folder")
    args = parser.parse_args()
    robot = ce.load_robot("paper_2tube")
    training = dataclasses.replace(ex.default_training(), progress=False)
    print(f"# recipes on validation seeds, n = {args.n}, noise {args.noise * 1e3:g} mm")
    print("\n| scenario | recipe | N = 1 | N = 2 | N = 3 | ratio to paper (N = 1/2/3) | s |")
    print("|---|---|---:|---:|---:|---|---:|")
    for sc in args.scenarios.split(","):
        seed0 = 90000 + 1000 * ce.load_scenario(sc).seed
        splits = {}
        for N in (1, 2, 3):
            spec = ex.DatasetSpec(sc, N, args.n, args.noise, seed0 + N)
            tr, te = ex.dataset_for(spec, robot, args.data).split(0.6, seed=0)
            splits[N] = (
                ex.training_data(tr, f"{sc} N={N}"),
                ex.training_data(te, f"{sc} N={N} test"),
            )
        paper = ex.PAPER["table3"][sc]["DDCA-transfer-opt"]
        for name, (enc, linear, cumulative) in RECIPES.items():
            t0 = time.perf_counter()
            errs = []
            for N in (1, 2, 3):
                model = train_ddca(
                    [splits[k][0] for k in range(1, N + 1)],
                    robot=robot,
                    mode="transfer_opt",
                    network=NetworkOptions(encoding=enc, linear_cascade=linear),
                    training=training,
                    cumulative=cumulative,
                )
                errs.append(ex.test_error(model, splits[N][1])[0])
            ratio = " / ".join(f"{e / p:.2f}" for e, p in zip(errs, paper, strict=True))
            cells = " | ".join(f"{e:.4f}" for e in errs)
            print(f"| {sc} | {name} | {cells} | {ratio} | {time.perf_counter() - t0:.0f} |")
    print(f"\n# paper (its own data): {ex.PAPER['table3']}")
    print(f"# numpy {np.__version__}")


if __name__ == "__main__":
    main()
