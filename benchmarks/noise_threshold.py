"""Where the laws stop settling as the delay measurement gets noisier: the exact law and the kernel DeepONets with the
delay filter (``tau_noise = sigma``), on the upwind plant and on the faithful plant, over the held-out pairs.

    PYTHONPATH=. python benchmarks/noise_threshold.py --data data/op_eval [--pairs 24] [--sigmas 0.005,0.01,0.02,0.05]
        [--models exact,deeponet-noisy] [--json]

For each sigma, each class and each plant: Gaussian noise of standard deviation sigma added once to the samples of each
held-out pair (seeded per pair and sigma), the backend built with ``tau_noise = sigma`` (the delay filter assumes
the noise it is told), the loop run for T = 15 in lockstep; printed: how many loops end at ||x(T)|| <= 0.05 ||x0||,
the median and the largest ||x(T)|| / ||x0||. The threshold is the smallest sigma at which the median loop no longer
ends below 0.05 ||x0||.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/op_eval", help="operator data set with the held-out pairs")
    p.add_argument("--pairs", type=int, default=24, help="held-out pairs per class")
    p.add_argument("--sigmas", default="0.005,0.01,0.02,0.05")
    p.add_argument("--models", default="exact,deeponet-noisy")
    p.add_argument("--variants", default="upwind,characteristics-history")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    from controller.backends import make_backend
    from training.evaluate import _cases
    from training.fleet import run_fleet
    from training.operator_data import load_operator_data
    from training.plants import make_variant_plant

    data = load_operator_data(args.data)
    cases = [c for c in _cases(data, args.pairs, 15.0) if c["row"] is not None]
    rows = []
    for sigma in [float(s) for s in args.sigmas.split(",")]:
        for v in args.variants.split(","):
            for cls in (1, 2):
                group = [c for c in cases if c["class"] == cls]
                taus = np.stack([c["sc"].tau_samples() for c in group])
                noisy = np.stack([t + np.random.default_rng([1000 + c["seed"], int(sigma * 1e6)]).normal(0, sigma,
                                                                                                       t.size)
                                  for t, c in zip(taus, group, strict=True)])
                span = float(max(taus.max(), noisy.max())) + 0.05
                for m in args.models.split(","):
                    t0 = time.perf_counter()
                    pairs = [make_variant_plant(c["sc"], v, history_span=span) for c in group]
                    sc0 = pairs[0][0]
                    run = run_fleet([pl for _, pl in pairs], make_backend(m, n=data.n, tau_noise=sigma), noisy,
                                    sc0.steps, sc0.control_period)
                    r = np.where(run.diverged, np.inf, run.ratio())
                    rows.append({"sigma": sigma, "variant": v, "class": f"D{cls}", "model": m, "loops": int(r.size),
                                 "settled": int((r <= 0.05).sum()), "median": float(np.median(r)),
                                 "max": float(r.max()), "seconds": round(time.perf_counter() - t0, 1)})
                    if not args.json:
                        x = rows[-1]
                        print(f"sigma {sigma:<6g} {v:<24} D{cls} {m:<16} settled {x['settled']:>2}/{x['loops']}  "
                              f"median {x['median']:.3g}  max {x['max']:.3g}", flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
