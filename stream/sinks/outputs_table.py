"""The one table of ``run.h5``'s datasets: path, units, description.

`Hdf5Sink` writes each entry's ``units`` and ``description`` as attributes of
the dataset; the README's outputs table is generated from it (`markdown_table`,
``python -m gelstream.stream.sinks.outputs_table README.md``) and a test
checks that the two agree; the figure style (`gelstream.tools.figstyle`) takes
its axis labels from it. Add a row here when a stage writes a new dataset.

Units are plain ASCII so that every HDF5 tool prints them: ``1`` for a
dimensionless number, ``px`` (pixels of the raw frame), ``s``, ``um^2``,
``count``, ``index`` (a frame number), ``bool``, ``code`` (see the dataset's
``codes`` attribute), ``ADU`` (camera counts), ``model units`` (the stress
model's).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from gelstream.analysis.timing import PHASES


@dataclass(frozen=True)
class Output:
    """One dataset of ``run.h5``.

    Attributes
    ----------
    path : str
        Path inside the file, without the leading ``/``.
    units : str
        Units (ASCII, see the module docstring).
    description : str
        What it holds, in words, with its sign convention.
    label : str
        Short name for an axis or legend (figures, rerun series); '' uses the description.
    """

    path: str
    units: str
    description: str
    label: str = ""

    @property
    def name(self) -> str:
        """The last path component (``metrics/q_abs`` -> ``q_abs``)."""
        return self.path.rsplit("/", 1)[-1]


PHASE_CODES: dict[int, str] = {code: name for name, code in PHASES.items()}
"""``/metrics/phase`` codes (stored as float, NaN before the phase is known)."""

_PER_PAIR = "one row per analysed pair (i-1, i)"
_STEP = "of the step i-1 -> i"

OUTPUTS: tuple[Output, ...] = (
    # frames
    Output("frames/index", "index", f"frame number i of the later frame of each pair; {_PER_PAIR}", "frame"),
    Output("frames/time_s", "s", "time since uncaging of frame i (the pair's key)", "time since uncaging"),
    Output("frames/image", "ADU", "the raw frames as the camera gave them (outputs.keep_frames)", "raw frame"),
    Output("frames/image_index", "index", "frame number of each row of /frames/image", "frame"),
    Output("frames/image_time_s", "s", "time since uncaging of each row of /frames/image", "time since uncaging"),
    Output("frames/uncaging_signal", "ADU",
           "per-frame robust (10 % trimmed) mean of the uncaging channel (of the analysed image when there is "
           "none), the signal t = 0 is found from; one row per frame received", "uncaging signal"),
    Output("frames/uncaging_signal_index", "index", "frame number of each row of /frames/uncaging_signal", "frame"),
    Output("frames/time_origin_s", "s", "source time of t = 0: 0 until t = 0 is found from the data, then the "
           "uncaging frame's source time (time_s = source time - this); kept live so that a resume (--resume) "
           "recovers the source's own times", "source time of t = 0"),
    # PIV
    Output("piv/x", "px", "column coordinate of the PIV window centres (dimension scale)", "x"),
    Output("piv/y", "px", "row coordinate of the PIV window centres (dimension scale)", "y"),
    Output("piv/u", "px", f"displacement along columns (+x) {_STEP}; rejected vectors hold replaced "
           "(interpolated) values, see /piv/valid", "u"),
    Output("piv/v", "px", f"displacement along rows (+y) {_STEP}; rejected vectors hold replaced values, "
           "see /piv/valid", "v"),
    Output("piv/valid", "bool", "True where the vector passed validation (False: replaced or not measured)",
           "valid vector"),
    Output("piv/quality", "1", "the engine's peak measure: correlation peak ratio (PIV) or confidence in [0, 1] "
           "(optical flow); NaN where undefined", "PIV quality"),
    Output("piv/predictor_used", "bool", "the pair's PIV was seeded with the field of the pair before (computed on "
           "the same worker; never at the first pair of a block of stream.block_pairs, so results do not depend "
           "on the number of workers)", "predictor used"),
    Output("piv/predictor_rejected", "bool", "the predictor was tried and dropped (too few valid vectors with it: "
           "the motion changed), the pair re-run from a seed or the full passes", "predictor rejected"),
    Output("piv/seed_used", "bool", "the pair's field started from the optical-flow (DIS) seed", "seed used"),
    Output("piv/seed_rejected", "bool", "the DIS seed was computed and dropped (it gave fewer valid vectors than "
           "the plain passes)", "seed rejected"),
    # metrics: strains (contraction is negative)
    Output("metrics/hencky_areal", "1", f"areal Hencky strain 0.5 ln det F {_STEP}, mean over the gel",
           "areal Hencky strain per step"),
    Output("metrics/hencky_areal_cum", "1", "areal Hencky strain accumulated along material paths since the "
           "first frame", "areal Hencky strain, accumulated"),
    Output("metrics/hencky_paper", "1", f"the paper's Hencky strain 0.5 ln(1 + Exx + Eyy) {_STEP}, mean over "
           "the gel", "paper's Hencky strain per step"),
    Output("metrics/hencky_paper_cum", "1", "the paper's Hencky strain summed frame by frame",
           "paper's Hencky strain, accumulated"),
    Output("metrics/boundary_hencky_cum", "1", "boundary Hencky strain 0.5 ln(A_i / A_first) from the segmented "
           "gel area (its edge at the local half step; metrics.segmentation_edge)",
           "boundary Hencky strain, accumulated"),
    Output("metrics/boundary_hencky_paper_cum", "1", "the paper's boundary strain (sqrt(A_i) - sqrt(A_i-1)) / "
           "sqrt(A_i-1), summed", "paper's boundary strain, accumulated"),
    Output("metrics/gel_area_um2", "um^2", "area of the segmented gel (its edge at the local half step, as the "
           "boundary strain's; metrics.segmentation_edge)", "gel area"),
    # metrics: order
    Output("metrics/cos2theta", "1", "the paper's C(t) = <cos 2 theta>, theta = 2 theta_p - <2 theta_p> over the "
           "gel's windows with a direction; in [-1, 1]", "cos 2θ (paper's C(t))"),
    Output("metrics/q_abs", "1", "the paper's |<exp(i 2 theta)>| over the gel's windows with a direction; "
           "in [0, 1]", "|Q|"),
    Output("metrics/q_abs_noise_floor", "1", "|Q| that random directions give for the windows counted, "
           "~sqrt(pi / 4N)", "|Q| noise floor"),
    Output("metrics/nematic_order", "1", "axis-free nematic order |<exp(2i theta_p)>| of the principal strain "
           "directions", "nematic order"),
    Output("metrics/nematic_order_weighted", "1", "nematic order with each window weighted by its strain "
           "anisotropy", "nematic order, anisotropy-weighted"),
    Output("metrics/nematic_order_noise_floor", "1", "nematic order that random directions give for the windows "
           "counted, sqrt(pi / 4N)", "nematic order noise floor"),
    Output("metrics/n_directed", "count", "gel windows with a direction (anisotropy at or above the floor)",
           "windows with direction"),
    Output("metrics/n_no_direction", "count", "gel windows whose strain anisotropy is below the floor (no "
           "direction, excluded from the order metrics)", "windows without direction"),
    Output("metrics/anisotropy_floor", "1", "strain anisotropy floor used: metrics.anisotropy_floor_noise_sd "
           "Rayleigh scales of the anisotropy the measured PIV noise gives (at least metrics.anisotropy_floor)",
           "anisotropy floor"),
    Output("metrics/piv_noise_px", "px", "PIV displacement noise SD of the pair, from the median-test residuals "
           "of the valid vectors in the gel", "PIV noise"),
    Output("metrics/linear_contractility", "1", f"the paper's linear contractility <Exx + Eyy> {_STEP}, mean "
           "over the gel (Green-Lagrange; not cos2theta's C(t))", "linear contractility"),
    # metrics: intermittency, activity, phase
    Output("metrics/kurtosis", "1", "Pearson kurtosis m4/m2^2 (non-excess, Gaussian = 3) of the newest causal "
           "row of the correlation matrix of the gel's accumulated Hencky fields (metrics.intermittency_field); "
           "NaN for a field below metrics.intermittency_snr_min times its noise SD", "kurtosis"),
    Output("metrics/activity", "model units", "stress-model activity <sigma^2> (sigma = G eps + eta deps/dt + "
           "zeta exp(-beta t) eps; with metrics.stress_model.tensor <sigma:sigma> on the Green-Lagrange tensor)",
           "activity ⟨σ²⟩"),
    Output("metrics/stress_m_ee", "1", "stress-model moment <eps^2> (tensor model: <eps:eps>) over the gel; "
           "with the two below the activity follows for any (G, eta, zeta, beta)", "moment ⟨ε²⟩"),
    Output("metrics/stress_m_ed", "1/s", "stress-model moment <eps deps/dt> (tensor: <eps:deps/dt>)",
           "moment ⟨ε ε̇⟩"),
    Output("metrics/stress_m_dd", "1/s^2", "stress-model moment <(deps/dt)^2> (tensor: <deps/dt:deps/dt>)",
           "moment ⟨ε̇²⟩"),
    Output("metrics/phase", "code", "phase of the run: " + ", ".join(f"{c} = {n}" for c, n in PHASE_CODES.items())
           + "; NaN before it is known (attribute codes)", "phase"),
    # metrics: quality
    Output("metrics/valid_fraction", "1", "fraction of PIV vectors that passed validation", "valid fraction"),
    Output("metrics/n_no_gradient", "count", "PIV nodes without a strain gradient (too few valid neighbours)",
           "nodes without gradient"),
    Output("metrics/n_invalid_j", "count", "PIV nodes with det F at or below metrics.j_min (excluded)",
           "nodes with invalid det F"),
    Output("metrics/bad_pair", "bool", "the pair is no evidence for any detector: a flash, defocused or empty "
           "frame in it, or its PIV valid fraction dropped (docs/detection.md); 1 yes, 0 no", "bad pair"),
    Output("metrics/outline_motion_px", "px", "how far the gel's outline moved in the pair (95th percentile of the "
           "outline-to-outline distance of the two frames' masks; NaN without both masks)", "outline motion"),
    Output("metrics/outline_unexplained_px", "px", "the outline's motion the PIV field leaves unexplained (95th "
           "percentile of the distance from the field-moved earlier outline to the later one)",
           "outline motion unexplained by PIV"),
    Output("metrics/unfollowed_pair", "bool", "the PIV did not follow the pair: the outline moved beyond a quarter "
           "of the first PIV window and the field explains less than half of it; the pair's strain is not measured "
           "and every accumulated strain misses its step (analysis_summary n_unfollowed_pairs; docs/sim.md); 1 yes, "
           "0 no", "unfollowed pair"),
    Output("metrics/n_lost_points", "count", "material points lost by the accumulation (left the grid or hit an "
           "undefined displacement)", "lost material points"),
    # maps (T x ny x nx on the PIV grid unless said)
    Output("maps/exx", "1", f"Green-Lagrange strain Exx {_STEP} on the PIV grid", "Exx"),
    Output("maps/eyy", "1", f"Green-Lagrange strain Eyy {_STEP} on the PIV grid", "Eyy"),
    Output("maps/exy", "1", f"Green-Lagrange strain Exy {_STEP} on the PIV grid", "Exy"),
    Output("maps/hencky_areal", "1", f"areal Hencky strain 0.5 ln det F {_STEP} on the PIV grid",
           "areal Hencky strain per step"),
    Output("maps/hencky_areal_cum_field", "1", "areal Hencky strain accumulated per material point, on the "
           "reference PIV grid", "areal Hencky strain, accumulated"),
    Output("maps/gel_mask", "bool", "segmented gel on the image grid (uint8, 1 = gel)", "gel mask"),
    # offline (whole run, written at close)
    Output("offline/correlation_matrix", "1", "C_ij of the strain fields of the frames in the history (oldest "
           "first; NaN rows: zero variance or below the SNR guard)", "correlation C_ij"),
    Output("offline/correlation_frames", "index", "frame number of each row of the correlation matrix", "frame"),
    Output("offline/kurtosis_offline", "1", "Pearson kurtosis of each full row of the correlation matrix",
           "kurtosis (full rows)"),
    Output("offline/correlation_mask", "bool", "windows correlated (uint8 on the PIV grid, 1 = used)",
           "correlation mask"),
    # events
    Output("events", "-", "detected events: kind, frame (when it happened, index), emitted_frame (the frame at "
           "whose arrival it was emitted live, index; -1 unknown), time_s (s since uncaging), confidence (1, in "
           "[0.5, 1], docs/detection.md), detail (text); kind uncaging: t = 0 found from the data; kind "
           "partial_slip (where the scene lists it): a wall slip that stopped while the gel held", "event"),
    # truth (simulated sources only)
    Output("truth/u", "px", f"true displacement along columns {_STEP} at the PIV window centres", "true u"),
    Output("truth/v", "px", f"true displacement along rows {_STEP} at the PIV window centres", "true v"),
    Output("truth/mean_areal_hencky", "1", f"true mean areal Hencky strain {_STEP}",
           "true areal Hencky strain per step"),
    Output("truth/detached", "code", "the simulated gel has let go of a wall: 1 yes, 0 no, -1 unknown",
           "detached (truth)"),
    Output("truth/hencky_window_cum", "1", "lattice: 0.5 ln det of the deformation gradient averaged over each PIV "
           "window, first frame to the later frame (reference grid; window-scale truth of hencky_areal_cum_field)",
           "true window Hencky strain (cum.)"),
    Output("truth/hencky_stencil_cum", "1", "lattice: the same over the square the strain plane fit sees "
           "(window + (k-1) step)", "true stencil Hencky strain (cum.)"),
    Output("truth/hencky_window_cum_mean", "1", "lattice: mean of truth/hencky_window_cum over its finite windows",
           "true window Hencky strain (cum., mean)"),
    Output("truth/area_hencky_cum", "1", "lattice: 0.5 ln(A/A0) of the network's material area "
           "(counts the torn strands to wall nodes that never let go)", "true material-area strain (cum.)"),
    Output("truth/outline_hencky_cum", "1", "lattice: 0.5 ln(A/A0) of the area inside the gel's outline "
           "(untorn material, holes filled; truth of boundary_hencky_cum)", "true boundary strain (cum.)"),
    Output("truth/wall_gap_px", "px", "lattice: how far the gel's edge is off its walls at the later frame (the "
           "larger over the walls of the median |x - x_pinned| of the wall's nodes; attribute detach_frame_edge: "
           "first frame >= 6 px)", "true wall gap"),
    Output("truth/wall_gap_outline_px", "px", "lattice: the same seen on the gel's outline: how much further from "
           "its wall the outline's median row is than at the first frame, the larger wall (as the masks measure "
           "it; attribute detach_frame_outline: first frame >= 6 px)", "true wall gap (outline)"),
    Output("truth/energy", "1", "lattice: E_sim = U_stretch + U_bend at the later frame (model units; the paper's "
           "ℰ_sim)", "E_sim"),
)

TABLE: dict[str, Output] = {o.path: o for o in OUTPUTS}
"""`OUTPUTS` by path."""


def describe(path: str) -> Output:
    """The table's row for a dataset, or a generic one for a name the table does not know.

    Parameters
    ----------
    path : str
        Path inside ``run.h5`` (a leading ``/`` is ignored).

    Returns
    -------
    Output
        The row; an unknown ``truth/<key>`` is a truth scalar of the source, any
        other unknown path gets units ``unknown`` (the sink logs it).
    """
    path = path.lstrip("/")
    if path in TABLE:
        return TABLE[path]
    group, _, name = path.rpartition("/")
    if group == "truth":
        return Output(path, "1", f"per-pair truth scalar '{name}' of the simulated source", name)
    return Output(path, "unknown", f"'{name}': not in gelstream's outputs table", name)


def axis_label(name: str) -> str:
    """``label (units)`` for a dataset path or a metric name (``q_abs`` -> ``|Q| (1)``)."""
    row = _lookup(name)
    units = row.units if row.units not in ("", "-", "unknown") else ""
    text = row.label or row.name
    return f"{text} ({units})" if units else text


def label(name: str) -> str:
    """The short words for a dataset path or metric name (legends, view names)."""
    row = _lookup(name)
    return row.label or row.name


def _lookup(name: str) -> Output:
    name = name.lstrip("/")
    if name in TABLE:
        return TABLE[name]
    for group in ("metrics", "maps", "piv", "frames", "truth", "offline"):
        if f"{group}/{name}" in TABLE:
            return TABLE[f"{group}/{name}"]
    return describe(name)


def attributes(path: str) -> dict[str, str]:
    """The attributes `Hdf5Sink` writes on a dataset: ``units``, ``description`` and, for codes, ``codes``."""
    row = describe(path)
    out = {"units": row.units, "description": row.description}
    if row.path == "metrics/phase":
        out["codes"] = json.dumps({str(c): n for c, n in PHASE_CODES.items()})
    elif row.path == "truth/detached":
        out["codes"] = json.dumps({"-1": "unknown", "0": "attached", "1": "detached"})
    return out


README_BEGIN = "<!-- outputs table: generated from stream/sinks/outputs_table.py, do not edit by hand -->"
README_END = "<!-- end of outputs table -->"


def markdown_table() -> str:
    """The README's outputs table (between `README_BEGIN` and `README_END`)."""
    lines = [README_BEGIN, "", "| path | units | what |", "|---|---|---|"]
    for o in OUTPUTS:
        what = o.description.replace("|", "\\|")
        lines.append(f"| `/{o.path}` | {o.units} | {what} |")
    lines += ["", README_END]
    return "\n".join(lines)


def write_readme(path: str) -> bool:
    """Replace the generated block of the README at ``path``; True when it changed.

    Raises
    ------
    ValueError
        The README has no `README_BEGIN` / `README_END` markers.
    """
    from pathlib import Path

    text = Path(path).read_text()
    start, end = text.find(README_BEGIN), text.find(README_END)
    if start < 0 or end < start:
        raise ValueError(f"{path} has no outputs-table markers: add the lines {README_BEGIN!r} and {README_END!r}")
    new = text[:start] + markdown_table() + text[end + len(README_END) :]
    if new != text:
        Path(path).write_text(new)
    return new != text


if __name__ == "__main__":
    import sys

    print("README updated" if write_readme(sys.argv[1] if len(sys.argv) > 1 else "README.md") else "up to date")
