"""Benchmark of the PIV presets and optical-flow engines against OpenPIV 0.26, side by side.

Synthetic particle images and filament-like textures (`gelstream.analysis.synthetic_images`)
with exactly known fields: a uniform sub-pixel shift, isotropic contraction
``u = -a (X - X0)`` (a = 0.01, 0.05), zero and a rotation. For every engine it
reports seconds per pair (median of repeats), RMS and bias of the error over
valid vectors, the invalid fraction, and the time ratio to OpenPIV ``windef``
64->32 and ``extended_search_area_piv`` W32 measured in the same run on the
same frames.

Run heavy runs under the shared lock::

    flock /tmp/gelstream-bench.lock .venv/bin/python tools/bench_piv.py \
        --json bench.json --plot docs/piv_speed_accuracy.png --peak-locking
    .venv/bin/python tools/bench_piv.py --quick
    flock /work/notes/heavy.lock .venv/bin/python tools/bench_piv.py --real-only --json real.json

The full run (and ``--real`` / ``--real-only``) adds OpenPIV's own real test pairs (shipped in the openpiv
package's ``data/``): ``test4`` (Camera1-0101/0102, 2304 x 1720, a moving cage in a seeded flow) and
the ``test5`` sequence
(Pattern_1..10 A/B, 1024², a tank whose right third is unseeded). They have no known truth: agreement is the
RMS difference to OpenPIV windef at its fine defaults (64 -> 32 -> 16 px, overlaps 32/16/8, 3 iterations),
over the vectors valid in both, and ``kept``, the share of the reference's valid vectors the engine also gives.

OpenPIV's windef deforms both frames symmetrically, so its vectors belong to the
midpoint between the frames; its truth is taken there (for ours and ESA: at the
frame-a position), so no engine is charged for a convention.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from gelstream.analysis import piv, warm_up
from gelstream.analysis import synthetic_images as si

ENGINES = ["fast", "balanced", "accurate", "fast+pred", "balanced+pred", "balanced/noseed", "dis", "farneback"]
OPENPIV = ["openpiv_esa_w32", "openpiv_windef_64_32"]


def fields_for(n: int) -> dict[str, si.Field]:
    c = (n - 1) / 2.0
    return {
        "uniform": si.uniform_field(0.37, -0.21),
        "contract_0.01": si.contraction_field(0.01, c, c),
        "contract_0.05": si.contraction_field(0.05, c, c),
        "zero": si.zero_field(),
        "rotation": si.rotation_field(np.deg2rad(0.5), c, c),
    }


def midpoint_truth(field: si.Field, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Displacement of the material whose midpoint position (X + u/2) is (x, y)."""
    gx, gy = np.meshgrid(x, y)
    px, py = gx.copy(), gy.copy()
    for _ in range(30):
        u, v = field(px, py)
        px, py = gx - u / 2, gy - v / 2
    return field(px, py)


def run_ours(name: str, a: np.ndarray, b: np.ndarray, cache: dict) -> Callable[[], tuple]:
    preset = name.split("+")[0].split("/")[0]
    engine = preset if preset in ("dis", "farneback") else "piv"
    preset = "balanced" if engine != "piv" else preset
    if name.endswith("+pred"):
        # the streaming case: the previous pair (same motion) seeds this one
        key = ("pred", preset)
        if key not in cache:
            cache[key] = piv(a, b, preset=preset)
        pred = cache[key]
        return lambda: _ours(piv(a, b, preset=preset, predictor=pred))
    if name == "balanced/noseed":  # the 64 -> 32 multipass without the DIS seed
        return lambda: _ours(piv(a, b, preset="balanced", seed="none"))
    if name.endswith("/w1"):  # one FFT thread (scipy workers=1)
        return lambda: _ours(piv(a, b, preset=preset, workers=1))
    return lambda: _ours(piv(a, b, preset=preset, engine=engine))


def warm(a: np.ndarray, b: np.ndarray) -> None:
    """Load every kernel (numba's cache, or compile it) and run each preset once on a corner, before any timing."""
    warm_up()
    for preset in ("fast", "balanced", "accurate"):
        piv(a[:128, :128], b[:128, :128], preset=preset)


def _ours(r) -> tuple:
    return r.x, r.y, r.u, r.v, r.valid, "frame_a", r.settings


WINDEF_CONFIGS = {
    "openpiv_windef_64_32": ((64, 32), (32, 16), 2),
    "openpiv_windef_64_32_16": ((64, 32, 16), (32, 16, 8), 3),  # OpenPIV's defaults: the fine reference
}


def run_openpiv(name: str, a: np.ndarray, b: np.ndarray) -> Callable[[], tuple]:
    from openpiv import pyprocess, windef
    from openpiv.settings import PIVSettings

    if name == "openpiv_esa_w32":

        def f():
            u, v, _ = pyprocess.extended_search_area_piv(
                a, b, window_size=32, overlap=16, dt=1, search_area_size=32, sig2noise_method="peak2peak"
            )
            x, y = pyprocess.get_coordinates(a.shape, search_area_size=32, overlap=16)
            ok = np.isfinite(u) & np.isfinite(v)
            return x[0] - 0.5, y[:, 0] - 0.5, u, v, ok, "frame_a"

        return f

    def g():
        s = PIVSettings()
        s.windowsizes, s.overlap, s.num_iterations = WINDEF_CONFIGS[name]
        s.show_plot = s.save_plot = False
        x, y, u, v, flags = windef.simple_multipass(a, b, s)
        ok = ~np.asarray(flags, bool) & np.isfinite(u) & np.isfinite(v)
        return x[0] - 0.5, y[::-1, 0] - 0.5, u, -v, ok, "midpoint"  # windef flips y and v

    return g


def measure(fn: Callable[[], tuple], pair: si.SyntheticPair, repeats: int) -> dict[str, Any]:
    times = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")  # OpenPIV warns and prints per call
            out = fn()
        times.append(time.perf_counter() - t)
    x, y, u, v, ok, convention = out[:6]
    tu, tv = midpoint_truth(pair.field, x, y) if convention == "midpoint" else pair.truth(x, y)
    ok = np.asarray(ok, bool) & np.isfinite(u) & np.isfinite(v)
    eu = (np.asarray(u, float) - tu)[ok]
    ev = (np.asarray(v, float) - tv)[ok]
    rms = float(np.sqrt(np.mean(eu**2 + ev**2) / 2)) if eu.size else float("nan")
    bias = float(max(abs(eu.mean()), abs(ev.mean()))) if eu.size else float("nan")
    return {
        "s_per_pair": float(np.median(times)),
        "rms_px": rms,
        "bias_px": bias,
        "invalid_fraction": float(1 - ok.mean()) if ok.size else 1.0,
        "n_vectors": int(ok.size),
    }


def fft_backends(n: int, repeats: int = 3) -> dict[str, float]:
    """scipy.fft (workers=2, batched) vs cv2.dft (one call per window): forward transforms of W32 step-16 windows."""
    import cv2
    import scipy.fft

    img = np.random.default_rng(0).random((n, n), dtype=np.float32)
    win = np.ascontiguousarray(np.lib.stride_tricks.sliding_window_view(img, (32, 32))[::16, ::16]).reshape(-1, 32, 32)

    def best(f):
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
        return float(np.median(ts))

    return {
        "windows": len(win),
        "scipy_rfft2_workers2_s": best(lambda: scipy.fft.rfft2(win, workers=2)),
        "scipy_rfft2_workers1_s": best(lambda: scipy.fft.rfft2(win, workers=1)),
        "cv2_dft_loop_s": best(lambda: [cv2.dft(w, flags=cv2.DFT_COMPLEX_OUTPUT) for w in win]),
    }


# ----------------------------------------------------------------------------- OpenPIV's real test pairs

REAL_ENGINES = ["fast", "balanced", "balanced/noseed", "accurate", "openpiv_windef_64_32"]
REFERENCE = "openpiv_windef_64_32_16"


def openpiv_data_dir(given: str | None = None) -> str:
    """The folder of OpenPIV's test images: ``given``, else the ``data/`` folder the openpiv package ships."""
    import os

    if given:
        return given
    import openpiv

    return os.path.join(os.path.dirname(openpiv.__file__), "data")


def real_pair_sets(data_dir: str, n_test5: int = 10) -> dict[str, list[tuple[str, np.ndarray, np.ndarray]]]:
    """OpenPIV's real test pairs: ``test4`` (Camera1-0101/0102, 2304 x 1720) and the ``test5`` sequence (1024²)."""
    import os

    import tifffile

    t4 = os.path.join(data_dir, "test4")
    sets = {"test4": [("Camera1-0101/0102", tifffile.imread(os.path.join(t4, "Camera1-0101.tif")),
                       tifffile.imread(os.path.join(t4, "Camera1-0102.tif")))]}
    t5 = os.path.join(data_dir, "test5")
    sets["test5"] = [(f"Pattern_{i}", tifffile.imread(os.path.join(t5, f"Pattern_{i}_A.tif")),
                      tifffile.imread(os.path.join(t5, f"Pattern_{i}_B.tif"))) for i in range(1, n_test5 + 1)]
    return sets


def _sample_reference(ref: tuple, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, ...]:
    """The reference field (bilinear) and its validity (nearest node) at midpoint positions ``(px, py)``."""
    from scipy.interpolate import RegularGridInterpolator

    rx, ry, ru, rv, rok = ref
    pts = np.stack([np.ravel(py), np.ravel(px)], -1)
    lin = {k: RegularGridInterpolator((ry, rx), f, bounds_error=False, fill_value=np.nan)
           for k, f in (("u", np.where(rok, ru, np.nan)), ("v", np.where(rok, rv, np.nan)))}
    near = RegularGridInterpolator((ry, rx), rok.astype(float), method="nearest", bounds_error=False, fill_value=0)
    shape = np.shape(px)
    return lin["u"](pts).reshape(shape), lin["v"](pts).reshape(shape), near(pts).reshape(shape) > 0.5


def agreement(out: tuple, ref: tuple) -> dict[str, float]:
    """RMS difference to the reference over vectors valid in both, and the share of reference vectors kept.

    Positions: our vectors sit at frame-a positions, windef's at the midpoint, so the reference is sampled
    at ``x + u/2`` for ours and at the vector's own position for windef.
    """
    x, y, u, v, ok, convention = out
    gx, gy = np.meshgrid(x, y)
    u, v = np.asarray(u, float), np.asarray(v, float)
    if convention == "frame_a":
        gx, gy = gx + np.nan_to_num(u) / 2, gy + np.nan_to_num(v) / 2
    ru, rv, rok = _sample_reference(ref, gx, gy)
    ok = np.asarray(ok, bool) & np.isfinite(u) & np.isfinite(v)
    both = ok & rok & np.isfinite(ru) & np.isfinite(rv)
    d2 = (u - ru) ** 2 + (v - rv) ** 2
    return {
        "rms_vs_ref_px": float(np.sqrt(np.mean(d2[both]) / 2)) if both.any() else float("nan"),
        "median_abs_vs_ref_px": float(np.median(np.sqrt(d2[both]))) if both.any() else float("nan"),
        "kept_of_ref": float(both.sum() / max(rok.sum(), 1)),
        "valid_fraction": float(ok.mean()) if ok.size else 0.0,
    }


def _timed(fn: Callable[[], tuple], repeats: int) -> tuple[float, tuple, float]:
    """Median and smallest wall time of ``repeats`` calls (the smallest is the least disturbed by other jobs)."""
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            out = fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), out, float(np.min(times))


def run_real(data_dir: str, *, n_test5: int, repeats: int, engines: list[str],
             sets: list[str] | None = None) -> list[dict[str, Any]]:
    """Every engine on OpenPIV's real pairs, timed, with its agreement to windef at OpenPIV's fine defaults."""
    rows = []
    header = (f"{'pair set':9} {'engine':24} {'s/pair':>8} {'x windef':>8} {'min s':>7} {'x (min)':>7} "
              f"{'rms vs ref':>10} {'med vs ref':>10} {'kept':>6} {'valid':>6} seed")
    print(header)
    print("-" * len(header))
    for set_name, pairs in real_pair_sets(data_dir, n_test5).items():
        if sets and set_name not in sets:
            continue
        warm(pairs[0][1], pairs[0][2])
        per: dict[str, list[dict[str, Any]]] = {e: [] for e in engines}
        for label, a, b in pairs:
            ref_t, ref_out, _ = _timed(run_openpiv(REFERENCE, a, b), 1)
            ref = (ref_out[0], ref_out[1], np.asarray(ref_out[2], float), np.asarray(ref_out[3], float),
                   np.asarray(ref_out[4], bool))
            for eng in engines:
                seeds: dict[str, Any] = {}
                if eng.startswith("openpiv"):
                    fn = run_openpiv(eng, a, b)
                else:
                    fn0 = run_ours(eng, a, b, {})

                    def fn(fn0=fn0, seeds=seeds):
                        o = fn0()
                        seeds.update(o[6])
                        return o[:6]
                rep = 1 if eng.startswith("openpiv") and not repeats else max(1, repeats)
                t, out, t_min = _timed(fn, rep)
                per[eng].append({"pair": label, "s_per_pair": t, "s_per_pair_min": t_min, **agreement(out, ref),
                                 "reference_s": ref_t,
                                 "seed": {k: v for k, v in seeds.items() if k.startswith("seed")}})
        wd = per.get("openpiv_windef_64_32", [])
        ref_times = [r["s_per_pair"] for r in wd]
        ref_min = [r["s_per_pair_min"] for r in wd]
        for eng in engines:
            rs = per[eng]
            row = {
                "set": set_name, "engine": eng, "pairs": len(rs), "shape": list(pairs[0][1].shape),
                "s_per_pair": float(np.mean([r["s_per_pair"] for r in rs])),
                "s_per_pair_min": float(np.mean([r["s_per_pair_min"] for r in rs])),
                "rms_vs_ref_px": float(np.sqrt(np.mean([r["rms_vs_ref_px"] ** 2 for r in rs]))),
                "median_abs_vs_ref_px": float(np.median([r["median_abs_vs_ref_px"] for r in rs])),
                "kept_of_ref": float(np.mean([r["kept_of_ref"] for r in rs])),
                "valid_fraction": float(np.mean([r["valid_fraction"] for r in rs])),
                "per_pair": rs,
            }
            row["speedup_vs_windef"] = (float(np.mean(ref_times)) / row["s_per_pair"]) if ref_times else float("nan")
            row["speedup_vs_windef_min"] = float(np.mean(ref_min)) / row["s_per_pair_min"] if ref_min else np.nan
            seeded = sum(1 for r in rs if r["seed"].get("seeded_by") == "dis" or "seed_gained" in r["seed"])
            note = f"{seeded}/{len(rs)} seeded" if not eng.startswith("openpiv") else ""
            print(f"{set_name:9} {eng:24} {row['s_per_pair']:8.3f} {row['speedup_vs_windef']:8.1f} "
                  f"{row['s_per_pair_min']:7.3f} {row['speedup_vs_windef_min']:7.1f} {row['rms_vs_ref_px']:10.4f} "
                  f"{row['median_abs_vs_ref_px']:10.4f} {row['kept_of_ref']:6.3f} {row['valid_fraction']:6.3f} {note}",
                  flush=True)
            rows.append(row)
    return rows


def predictor_step(n: int, presets: tuple[str, ...] = ("fast", "balanced")) -> list[dict[str, Any]]:
    """Each pair with and without the previous pair's field as predictor, through two step changes of motion.

    Pairs 0-3: contraction a = 0.01; pair 4: a step to a = 0.02 plus a (6, -4) px shift; 5-6 the same;
    pair 7: a step to a uniform (0.3, 0.2) px shift; 8 the same (particle images, exact truth).
    """
    c = (n - 1) / 2.0

    def combo(a: float, du: float, dv: float) -> si.Field:
        cf = si.contraction_field(a, c, c)
        return lambda x, y: tuple(np.asarray(t) + d for t, d in zip(cf(x, y), (du, dv), strict=True))

    motions = [combo(0.01, 0, 0)] * 4 + [combo(0.02, 6.0, -4.0)] * 3 + [combo(0.0, 0.3, 0.2)] * 2
    pairs = [si.particle_pair((n, n), f, seed=20 + i) for i, f in enumerate(motions)]
    piv(pairs[0].frame_a[:256, :256], pairs[0].frame_b[:256, :256])
    rows = []
    for preset in presets:
        prev = None
        for i, p in enumerate(pairs):
            for mode in ("none", "pred"):
                t = time.perf_counter()
                r = piv(p.frame_a, p.frame_b, preset=preset, predictor=prev if mode == "pred" else None)
                dt = time.perf_counter() - t
                tu, tv = p.truth(r.x, r.y)
                ok = r.valid
                rms = float(np.sqrt(np.mean((r.u - tu)[ok] ** 2 + (r.v - tv)[ok] ** 2) / 2)) if ok.any() else np.nan
                rows.append({"size": n, "preset": preset, "pair": i, "mode": mode, "s": dt, "rms_px": rms,
                             "invalid": float(1 - ok.mean()),
                             "rejected": bool(r.settings.get("predictor_rejected", False))})
                if mode == "pred":
                    prev = r
                print(f"{n:5d} {preset:9} pair {i} {mode:4} {dt:7.3f} s  rms {rms:7.4f}  invalid {1 - ok.mean():.3f}"
                      f"  rejected {rows[-1]['rejected']}", flush=True)
    return rows


def peak_locking(n: int = 256) -> list[dict[str, Any]]:
    """Bias against the fractional shift for each sub-pixel fit and deformation interpolation (particles)."""
    rows = []
    fracs = np.linspace(0.05, 0.95, 10)
    pairs = [si.particle_pair((n, n), si.uniform_field(2 + f, -1 - f), seed=i) for i, f in enumerate(fracs)]
    configs = [
        ("fast (offset only)", {"preset": "fast"}),
        ("single pass W32, gauss3, no overlap correction", {"preset": "fast", "windows": (32,),
                                                            "overlap_correction": False}),
        ("single pass W32, gauss3", {"preset": "fast", "windows": (32,)}),
        ("single pass W32, parabolic", {"preset": "fast", "windows": (32,), "subpixel": "parabolic"}),
        ("single pass W32, gauss2d", {"preset": "fast", "windows": (32,), "subpixel": "gauss2d"}),
        ("balanced, bspline", {"preset": "balanced"}),
        ("balanced, catmull-rom cubic", {"preset": "balanced", "interp": "cubic"}),
        ("balanced, cv2 cubic", {"preset": "balanced", "interp": "cv2_cubic"}),
        ("balanced, cv2 linear", {"preset": "balanced", "interp": "cv2_linear"}),
    ]
    for label, kw in configs:
        biases = []
        for f, p in zip(fracs, pairs, strict=True):
            r = piv(p.frame_a, p.frame_b, **kw)
            biases.append(float(np.mean(r.u[r.valid]) - (2 + f)))
        rows.append({"config": label, "max_abs_bias_px": float(np.max(np.abs(biases))), "bias_by_fraction": biases})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="512² only, fewer cases, 2 repeats")
    ap.add_argument("--sizes", type=int, nargs="*", default=None, help="frame sides, px (default 512 1024 2048)")
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats (median reported)")
    ap.add_argument("--no-openpiv", action="store_true", help="skip OpenPIV")
    ap.add_argument("--fields", nargs="*", default=None, help="subset of fields (uniform, contract_0.01, ...)")
    ap.add_argument("--textures", nargs="*", default=None, help="subset of textures (particles, filaments)")
    ap.add_argument("--json", type=str, default=None, help="write all results to this JSON file")
    ap.add_argument("--plot", type=str, default=None, help="write the speed/accuracy plot (PNG)")
    ap.add_argument("--peak-locking", action="store_true", help="also measure peak locking (bias vs fractional shift)")
    ap.add_argument("--predictor-step", type=int, nargs="*", default=None, metavar="N",
                    help="only the cross-pair predictor through step changes of motion, at N² (e.g. 1024 2048)")
    ap.add_argument("--real", action="store_true",
                    help="also run OpenPIV's real test pairs with --quick or --sizes (the full run always does)")
    ap.add_argument("--no-real", action="store_true", help="skip OpenPIV's real test pairs")
    ap.add_argument("--real-only", action="store_true", help="only the real test pairs (no synthetic rows)")
    ap.add_argument("--openpiv-data", default=None, help="folder of OpenPIV's test images (default: the package's)")
    ap.add_argument("--real-sets", nargs="*", default=None, choices=["test4", "test5"],
                    help="only these real pair sets (default both)")
    ap.add_argument("--real-engines", nargs="*", default=None,
                    help=f"engines of the real-pair rows (default {' '.join(REAL_ENGINES)}; also e.g. balanced/w1)")
    ap.add_argument("--engines", nargs="*", default=None,
                    help=f"engines of the synthetic rows (default {' '.join(ENGINES + OPENPIV)})")
    ap.add_argument("--test5-pairs", type=int, default=None, help="pairs of the test5 sequence (default 10, quick 3)")
    args = ap.parse_args(argv)
    if args.predictor_step is not None:
        rows = [r for n in (args.predictor_step or [1024]) for r in predictor_step(n)]
        if args.json:
            with open(args.json, "w") as fh:
                json.dump({"predictor_step": rows}, fh, indent=1)
        return 0
    if args.real_only:
        n5 = args.test5_pairs or (3 if args.quick else 10)
        real = run_real(openpiv_data_dir(args.openpiv_data), n_test5=n5, repeats=args.repeats or 3,
                        engines=args.real_engines or REAL_ENGINES, sets=args.real_sets)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump({"real_pairs": real}, fh, indent=1, default=str)
        return 0
    sizes = args.sizes or ([512] if args.quick else [512, 1024, 2048])
    repeats = args.repeats or (2 if args.quick else 3)
    textures = {"particles": si.particle_pair, "filaments": si.filament_pair}
    textures = {k: v for k, v in textures.items() if args.textures is None or k in args.textures}
    engines = args.engines or (ENGINES + ([] if args.no_openpiv else OPENPIV))
    results: list[dict[str, Any]] = []
    header = (
        f"{'size':>5} {'texture':9} {'field':13} {'engine':22} {'s/pair':>8} {'rms px':>8} {'bias px':>8} "
        f"{'invalid':>7} {'x windef':>8} {'x ESA':>7}"
    )
    print(header)
    print("-" * len(header))
    for n in sizes:
        fields = fields_for(n)
        if args.quick:
            fields = {k: fields[k] for k in ("uniform", "contract_0.01", "zero")}
        if args.fields:
            fields = {k: v for k, v in fields.items() if k in args.fields}
        for tex, make in textures.items():
            for fname, field in fields.items():
                pair = make((n, n), field, seed=7)
                a, b = pair.frame_a, pair.frame_b
                warm(a, b)
                cache: dict = {}
                rows = []
                for eng in engines:
                    fn = run_openpiv(eng, a, b) if eng.startswith("openpiv") else run_ours(eng, a, b, cache)
                    rep = 1 if (eng.startswith("openpiv") and n >= 2048 and not args.repeats) else repeats
                    rows.append({"size": n, "texture": tex, "field": fname, "engine": eng, **measure(fn, pair, rep)})
                ref = {r["engine"]: r["s_per_pair"] for r in rows}
                for r in rows:
                    r["speedup_vs_windef"] = ref.get("openpiv_windef_64_32", float("nan")) / r["s_per_pair"]
                    r["speedup_vs_esa"] = ref.get("openpiv_esa_w32", float("nan")) / r["s_per_pair"]
                    print(
                        f"{n:5d} {tex:9} {fname:13} {r['engine']:22} {r['s_per_pair']:8.3f} {r['rms_px']:8.4f} "
                        f"{r['bias_px']:8.4f} {r['invalid_fraction']:7.3f} {r['speedup_vs_windef']:8.1f} "
                        f"{r['speedup_vs_esa']:7.1f}",
                        flush=True,
                    )
                results += rows
    extra: dict[str, Any] = {"fft_backends": {n: fft_backends(n) for n in sizes[-1:]}}
    if (args.real or not (args.quick or args.sizes)) and not args.no_real and not args.no_openpiv:
        print()
        n5 = args.test5_pairs or (3 if args.quick else 10)
        extra["real_pairs"] = run_real(openpiv_data_dir(args.openpiv_data), n_test5=n5, repeats=repeats,
                                       engines=args.real_engines or REAL_ENGINES, sets=args.real_sets)
    print("\nFFT of W32 step-16 windows (forward only):", json.dumps(extra["fft_backends"]))
    if args.peak_locking:
        extra["peak_locking"] = peak_locking()
        print("\npeak locking (max |bias| over fractional shifts 0.05..0.95, particles 256², px):")
        for row in extra["peak_locking"]:
            print(f"  {row['config']:48} {row['max_abs_bias_px']:.4f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"results": results, **{k: v for k, v in extra.items()}}, fh, indent=1, default=str)
    if args.plot:
        plot(results, args.plot)
    return 0


def plot(results: list[dict[str, Any]], path: str, *, formats: tuple[str, ...] | None = None) -> list:
    """Seconds per pair against RMS error, largest size, uniform shift and a = 0.01 contraction (shared style)."""
    import matplotlib.ticker
    from matplotlib.lines import Line2D

    from gelstream.tools import figstyle as fs

    n = max(r["size"] for r in results)
    fig, axes = fs.figure(2, 1, width_in=11, height_in=4.5)
    families = (("gelstream", fs.run_color(0)), ("OpenPIV", fs.run_color(1)))
    textures = (("particles", "o"), ("filaments", "s"))
    for ax, field in zip(axes, ("uniform", "contract_0.01"), strict=True):
        named = []
        for tex, marker in textures:
            for r in results:
                if r["size"] == n and r["field"] == field and r["texture"] == tex and np.isfinite(r["rms_px"]):
                    color = families[1][1] if r["engine"].startswith("openpiv") else families[0][1]
                    ax.scatter(r["s_per_pair"], r["rms_px"], marker=marker, color=color, s=28, zorder=3)
                    if tex == "particles":  # one name per engine (particles); the filament point is its square
                        named.append((r["s_per_pair"], r["rms_px"], r["engine"]))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.autoscale_view()
        placed: list[tuple[float, float]] = []
        for x, y, name in sorted(named):
            px, py = ax.transData.transform((x, y))
            dy = 3
            while any(abs(px - qx) < 70 and abs(py + dy - qy) < 9 for qx, qy in placed):
                dy -= 10  # the next free line below: labels never overlap
            placed.append((px, py + dy))
            ax.annotate(name, (x, y), xytext=(4, dy), textcoords="offset points", fontsize=6.5, color="0.25",
                        arrowprops={"arrowstyle": "-", "color": "0.6", "lw": 0.5} if dy < 0 else None)  # fmt: skip
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.set_xlabel("time per frame pair (s, 2 cores)")
        ax.set_ylabel("RMS displacement error (px)")
        what = "uniform shift" if field == "uniform" else "contraction, a = 0.01 per frame"
        ax.set_title(f"{n} × {n} px frames, {what}")
        ax.grid(True, which="both", alpha=0.25)
    handles = [Line2D([], [], ls="", marker="o", color=c, label=f"{name} engines") for name, c in families]
    handles += [Line2D([], [], ls="", marker=m, color="0.4", label=f"{t} texture") for t, m in textures]
    axes[1].legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fs.save(fig, path, formats=formats)


def replot(json_path: str, path: str, formats: tuple[str, ...] | None = None) -> list:
    """Redraw the figure from a ``--json`` file of an earlier run (no new measurement)."""
    with open(json_path) as fh:
        return plot(json.load(fh)["results"], path, formats=formats)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--replot":  # --replot BENCH.json OUT.png [pdf,svg]
        replot(sys.argv[2], sys.argv[3], tuple(sys.argv[4].split(",")) if len(sys.argv) > 4 else None)
        raise SystemExit(0)
    raise SystemExit(main())
