"""Measure the numbers quoted in docs/numerics.md (paper vs areal Hencky, accumulation, |Q| floor, Levene).

    .venv/bin/python tools/numerics_note.py [--json out.json]

Everything is PIV-free (exact or exact-plus-noise displacement fields) unless said.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from scipy import stats


def _field(F, n=32, spacing=16.0, noise=0.0, rng=None):
    from gelstream.tests.strain_truth import affine_field

    return affine_field(F, n=n, spacing=spacing, noise_px=noise, rng=rng)


def single_step_formulas() -> list[dict]:
    """Paper formula vs areal Hencky for single large steps (exact fields)."""
    from gelstream.analysis.strain import nanmean_or_nan, strain_field

    cases = {
        "simple shear gamma=0.3": np.array([[1.0, 0.3], [0.0, 1.0]]),
        "pure shear lambda=1.3": np.diag([1.3, 1 / 1.3]),
        "uniaxial contraction 0.3 (F=diag(0.7,1))": np.diag([0.7, 1.0]),
        "uniaxial, log strain -0.3 (F=diag(e^-0.3,1))": np.diag([np.exp(-0.3), 1.0]),
        "isotropic contraction 0.1 (F=0.9 I)": np.diag([0.9, 0.9]),
    }
    out = []
    for name, F in cases.items():
        st = strain_field(_field(F))
        out.append({"case": name, "areal_0.5lnJ": nanmean_or_nan(st.hencky_areal),
                    "paper_0.5ln(1+Exx+Eyy)": nanmean_or_nan(st.hencky_paper),
                    "truth_0.5lnJ": 0.5 * float(np.log(np.linalg.det(F)))})
    return out


def incremental_formulas(n_steps: int = 100) -> list[dict]:
    """The same total deformations reached in n small steps, summed frame by frame."""
    from gelstream.analysis.accumulate import LagrangianAccumulator, PaperAccumulator
    from gelstream.analysis.strain import nanmean_or_nan, strain_field

    cases = {
        "uniaxial to log strain -0.3": np.diag([np.exp(-0.3 / n_steps), 1.0]),
        "pure shear to log strain 0.3": np.diag([np.exp(0.3 / n_steps), np.exp(-0.3 / n_steps)]),
        "simple shear to gamma 0.3": np.array([[1.0, 0.3 / n_steps], [0.0, 1.0]]),
    }
    out = []
    for name, F in cases.items():
        lag, pap = LagrangianAccumulator(), PaperAccumulator()
        for _ in range(n_steps):
            f = _field(F, n=32)
            st = strain_field(f)
            lag.add(f, st)
            pap.add(nanmean_or_nan(st.hencky_paper))
        out.append({"case": f"{name} in {n_steps} steps", "areal_cum": lag.mean_cum, "paper_cum": pap.total,
                    "truth": 0.5 * n_steps * float(np.log(np.linalg.det(F)))})
    return out


def noise_only_sums(n_frames: int = 300, noise_px: float = 0.1, spacing: float = 16.0, seeds: int = 10) -> dict:
    """Sums over noise-only frames (no deformation, Gaussian noise on u and v)."""
    from gelstream.analysis.accumulate import LagrangianAccumulator, PaperAccumulator
    from gelstream.analysis.strain import nanmean_or_nan, strain_field

    res = {"paper": [], "areal_lagrangian": [], "areal_fixed_grid": []}
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        lag, pap, fixed = LagrangianAccumulator(), PaperAccumulator(), 0.0
        for _ in range(n_frames):
            f = _field(np.eye(2), n=32, spacing=spacing, noise=noise_px, rng=rng)
            st = strain_field(f)
            lag.add(f, st)
            pap.add(nanmean_or_nan(st.hencky_paper))
            fixed += nanmean_or_nan(st.hencky_areal)
        res["paper"].append(pap.total)
        res["areal_lagrangian"].append(lag.mean_cum)
        res["areal_fixed_grid"].append(fixed)
    return {"n_frames": n_frames, "noise_px": noise_px, "spacing_px": spacing, "seeds": seeds,
            **{k: {"mean": float(np.mean(v)), "sd": float(np.std(v, ddof=1))} for k, v in res.items()}}


def fixed_vs_lagrangian(n: int = 48, spacing: float = 8.0, n_steps: int = 60) -> dict:
    """Rotating heterogeneous flow (rigid rotation + an off-centre contracting spot)."""
    from gelstream.analysis.accumulate import LagrangianAccumulator, fixed_grid_cumulative
    from gelstream.analysis.strain import strain_field
    from gelstream.tests.strain_truth import swirl_truth

    fields, truth, (gx, gy, c) = swirl_truth(n, spacing, n_steps)
    inner = np.hypot(gx - c, gy - c) < 0.35 * n * spacing
    acc = LagrangianAccumulator()
    strains = []
    for f in fields:
        st = strain_field(f)
        strains.append(st)
        acc.add(f, st)
    lag = acc.cum_field
    fixed = fixed_grid_cumulative(strains)
    t = truth[inner]
    return {
        "n_steps": n_steps, "grid": n, "truth_mean": float(t.mean()),
        "lagrangian_mean": float(np.nanmean(lag[inner])), "fixed_grid_mean": float(np.nanmean(fixed[inner])),
        "lagrangian_mean_rel_err": float(np.nanmean(lag[inner]) / t.mean() - 1),
        "fixed_grid_mean_rel_err": float(np.nanmean(fixed[inner]) / t.mean() - 1),
        "lagrangian_rms": float(np.sqrt(np.nanmean((lag - truth)[inner] ** 2))),
        "fixed_grid_rms": float(np.sqrt(np.nanmean((fixed - truth)[inner] ** 2))),
        "truth_rms": float(np.sqrt(np.mean(t**2))),
    }


def q_noise_floor(reps: int = 200, noise_px: float = 0.05) -> list[dict]:
    """|Q| of isotropic contraction plus noise vs sqrt(pi/4N)."""
    from gelstream.analysis.order import nematic_order
    from gelstream.analysis.strain import strain_field

    out = []
    for k in (3, 5):
        for n in (16, 32, 64):
            rng = np.random.default_rng(k * 100 + n)
            qs, floor = [], None
            for _ in range(reps):
                st = strain_field(_field(np.diag([0.99, 0.99]), n=n, noise=noise_px, rng=rng), k=k)
                o = nematic_order(st.exx, st.eyy, st.exy, anisotropy_floor=1e-4)
                qs.append(o.q_abs)
                floor = o.q_abs_noise_floor
            out.append({"k": k, "N": n * n, "mean_q_abs": float(np.mean(qs)), "sqrt(pi/4N)": floor,
                        "ratio": float(np.mean(qs) / floor)})
    return out


def levene_centres() -> dict:
    """Levene mean vs median centre on skewed (exponential) samples of equal variance, false-positive rate."""
    rng = np.random.default_rng(0)
    reps, n = 2000, 30
    hits = {"mean": 0, "median": 0}
    for _ in range(reps):
        a, b = rng.exponential(1.0, n), rng.exponential(1.0, n)
        for c in hits:
            hits[c] += stats.levene(a, b, center=c).pvalue < 0.05
    return {"samples": "two exponential(1), n=30 each, 2000 repeats",
            "false_positive_rate_at_0.05": {c: hits[c] / reps for c in hits}}


def main(argv: list[str] | None = None) -> int:
    """Print every measurement (and write JSON if asked)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    res = {
        "single_step": single_step_formulas(),
        "incremental": incremental_formulas(),
        "noise_only": noise_only_sums(),
        "fixed_vs_lagrangian": fixed_vs_lagrangian(),
        "q_noise_floor": q_noise_floor(),
        "levene": levene_centres(),
    }
    print(json.dumps(res, indent=2))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
