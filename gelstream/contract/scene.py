"""The scene: a validated description of one experiment and how to analyse it.

A scene is loaded from TOML (`load_scene`) and drives the whole pipeline: the
source, the PIV preset, which metrics and event detectors run, the outputs.
Unknown keys are rejected with the key named. Units are in field names.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from gelstream.errors import ConfigError

SCENE_SCHEMA_VERSION = 1
START_UP_S = 120.0
"""Default of `StreamConfig.start_up_s`."""
MAX_TIME_S = 1e7
"""Largest |time| a scene may give, s (116 days): beyond it, a typo, and float arithmetic on it overflows."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _check_channels(channel: int | None, uncaging_channel: int | None) -> None:
    if uncaging_channel is not None and uncaging_channel == (channel or 0):
        raise ValueError(
            f"source.uncaging_channel={uncaging_channel} is the analysed channel (source.channel={channel}): "
            "give the other channel, or drop uncaging_channel"
        )


class TiffSourceConfig(_Strict):
    """Replay of a recorded TIFF: multi-page, ImageJ hyperstack, OME-TIFF or a folder."""

    kind: Literal["tiff"] = Field(description="Source kind.")
    path: Path = Field(description="A TIFF file or a folder of TIFFs (natural order).")
    pacing: Literal["realtime", "speed", "max"] = Field(
        "max",
        description="realtime: one frame per interval; speed: interval/speed_factor; "
        "max: as fast as consumers take them (backpressure, nothing dropped).",
    )
    speed_factor: float = Field(1.0, gt=0, description="Replay speed multiplier for pacing='speed'.")
    time_axis: str | None = Field(
        None,
        description="Axis letter holding the time points of a hyperstack (None: T, or the page axis of a "
        "plain multi-page TIFF).",
    )
    channel: int | None = Field(None, ge=0, description="Channel (C index) to replay from a multi-channel file.")
    uncaging_channel: int | None = Field(
        None, ge=0, description="Channel (C index) whose step up marks the uncaging (NADH/DAPI); only its "
        "per-frame robust mean is used (None: none)."
    )
    z_index: int | None = Field(None, ge=0, description="Z slice to replay from a file with several slices.")
    max_frame_px: int = Field(
        16384, ge=16, le=1 << 20, description="Frames of more than max_frame_px squared pixels are refused before "
        "anything is allocated (a damaged header can declare any size)."
    )


    @model_validator(mode="after")
    def _channels(self) -> TiffSourceConfig:
        _check_channels(self.channel, self.uncaging_channel)
        return self


class FolderWatchSourceConfig(_Strict):
    """Live mode: pick up TIFFs as the microscope writes them into a folder."""

    kind: Literal["folder_watch"] = Field(description="Source kind.")
    path: Path = Field(description="Folder the microscope writes into.")
    pattern: str = Field("*.tif*", description="Glob of files to pick up.")
    stop_file: str = Field("STOP", description="Name of a file whose appearance ends the run.")
    timeout_s: float = Field(60.0, gt=0, description="End the run when no new file arrives for this long.")
    settle_s: float = Field(0.5, ge=0, description="A file counts as complete once its size is stable this long.")
    poll_s: float = Field(0.1, gt=0, description="Polling period of the folder.")
    channel: int | None = Field(None, ge=0, description="Channel (C index) to analyse from multi-channel files.")
    uncaging_channel: int | None = Field(
        None, ge=0, description="Channel (C index) whose step up marks the uncaging; only its per-frame robust "
        "mean is used (None: none)."
    )


    @model_validator(mode="after")
    def _channels(self) -> FolderWatchSourceConfig:
        _check_channels(self.channel, self.uncaging_channel)
        return self


class SyntheticSourceConfig(_Strict):
    """Simulated camera: a fluorescence-like texture moved by a known displacement sequence, with the
    artefacts of a real uncaging experiment (see acquisition.synthetic)."""

    kind: Literal["synthetic"] = Field(description="Source kind.")
    motion: Literal["still", "free", "pinned-detach", "pinned-holds", "hourglass"] = Field(
        "pinned-detach", description="Known displacement sequence (see acquisition.synthetic)."
    )
    n_frames: int = Field(60, ge=2, le=100_000, description="Number of frames to produce.")
    height_px: int = Field(256, ge=16, description="Frame height in px.")
    width_px: int = Field(256, ge=16, description="Frame width in px.")
    seed: int = Field(0, description="Seed of the texture and noise (no global RNG).")
    strain_rate_per_frame: float = Field(
        0.004, ge=0, le=0.1, description="Peak areal contraction rate per frame (dimensionless)."
    )
    detach_frame: int = Field(
        30, ge=1, description="Frame at which the gel lets go (pinned-detach; absolute index, > uncaging_frame)."
    )
    detach_wall: Literal["both", "left", "right"] = Field(
        "both", description="Which wall lets go (pinned-detach): one wall moves the gel edge away from it only."
    )
    detach_ramp_frames: float = Field(
        0.0, ge=0, le=100, description="Time constant, frames, over which the detaching gel's speed builds up "
        "(pinned-detach; 0: at once)."
    )
    uncaging_frame: int = Field(
        0, ge=0, description="Frame of the UV uncaging: before it no motion, the uncaging channel steps up at it."
    )
    channels: Literal[1, 2] = Field(
        1, description="2 adds channel 1, the dim uncaging (NADH/DAPI-like) channel that steps up at uncaging_frame."
    )
    flash_frames: list[int] = Field(
        default_factory=list, description="UV-flash frames: abnormally bright analysed channel, may saturate."
    )
    defocus_frames: list[int] = Field(default_factory=list, description="Defocused frames: blurred, lower contrast.")
    bleach_per_min: float = Field(
        0.0, ge=0, lt=100, description="Photobleaching, % of the signal lost per minute (at the scene interval)."
    )
    drift_px_per_frame: tuple[float, float] = Field(
        (0.0, 0.0), description="Rigid stage drift (dx, dy) per frame, px; part of the true displacement."
    )
    texture: Literal["blobs", "particles", "filaments", "photo"] = Field(
        "blobs", description="Texture: blobs and short filaments, PIV particles, long fibres, or a photograph."
    )
    gel_width_px: int | None = Field(
        None, ge=4, description="Width of a finite gel body in frame 0, px (None: the gel extends past the frame)."
    )
    gel_height_px: int | None = Field(
        None, ge=4, description="Height of a finite gel body in frame 0, px (None: the gel extends past the frame)."
    )
    noise_rel: float = Field(0.02, ge=0, le=1, description="Camera noise relative to the signal range.")
    pacing: Literal["realtime", "max"] = Field("max", description="Pace at the interval or as fast as consumed.")

    @model_validator(mode="after")
    def _timeline(self) -> SyntheticSourceConfig:
        if self.motion == "pinned-detach" and not self.detach_frame > self.uncaging_frame:
            raise ValueError(
                f"source.detach_frame={self.detach_frame} must be > source.uncaging_frame={self.uncaging_frame} "
                "(the gel lets go after uncaging): raise detach_frame or lower uncaging_frame"
            )
        for name in ("flash_frames", "defocus_frames"):
            bad = [i for i in getattr(self, name) if not 0 <= i < self.n_frames]
            if bad:
                raise ValueError(
                    f"source.{name}={bad} outside the run: give frame indices 0..{self.n_frames - 1}"
                )
        return self


class LatticeSourceConfig(_Strict):
    """The lattice active-gel simulation rendered to frames (sim/)."""

    kind: Literal["lattice"] = Field(description="Source kind.")
    scene: str = Field("pinned-detach", description="Named sim scene (any of gelstream.sim.scenes.SCENES).")
    size: int = Field(10, ge=4, le=200, description="Lattice side length in nodes.")
    duration_s: float = Field(600.0, gt=0, description="Simulated duration (s of experiment).")
    frames_every_s: float = Field(10.0, gt=0, description="Simulated time between rendered frames.")
    render_px: int = Field(256, ge=32, le=4096, description="Rendered frame side in px.")
    dye_per_px2: float = Field(
        0.0, ge=0, le=4, description="Dense dye points per px^2 filling the gel (camera option; 0: filaments only)."
    )
    seed: int = Field(0, description="Seed of lattice, motors and camera noise.")
    integrator: str = Field("backward_euler", description="Integrator name (sim registry).")

    @field_validator("scene")
    @classmethod
    def _known_scene(cls, v: str) -> str:
        from gelstream.sim.scenes import SCENES  # only lattice scenes pay for importing the simulator

        if v not in SCENES:
            raise ValueError(f"source.scene={v!r} is not a sim scene: use one of {sorted(SCENES)}")
        return v


SourceConfig = Annotated[
    TiffSourceConfig | FolderWatchSourceConfig | SyntheticSourceConfig | LatticeSourceConfig,
    Field(discriminator="kind"),
]


class BoundaryConfig(_Strict):
    """How the gel is held: between two walls (pinned) or not at all (free)."""

    kind: Literal["pinned", "free"] = Field("free", description="Boundary condition.")
    left_wall_px: float | None = Field(None, description="Column of the left wall (pinned), px.")
    right_wall_px: float | None = Field(None, description="Column of the right wall (pinned), px.")

    @model_validator(mode="after")
    def _walls(self) -> BoundaryConfig:
        if self.kind == "pinned":
            if self.left_wall_px is None or self.right_wall_px is None:
                raise ValueError("boundary.kind='pinned' needs left_wall_px and right_wall_px")
            if not self.left_wall_px < self.right_wall_px:
                raise ValueError(
                    f"boundary.left_wall_px={self.left_wall_px} must be < right_wall_px={self.right_wall_px}"
                )
        return self


class RoiConfig(_Strict):
    """Rectangular region of interest, px, half-open [x0, x1) x [y0, y1)."""

    x0_px: int = Field(0, ge=0, description="First column.")
    y0_px: int = Field(0, ge=0, description="First row.")
    x1_px: int | None = Field(None, description="One past the last column (None: image width).")
    y1_px: int | None = Field(None, description="One past the last row (None: image height).")


class PivConfig(_Strict):
    """PIV engine and preset; overrides are passed to `gelstream.analysis.piv`."""

    preset: Literal["fast", "balanced", "accurate"] = Field("balanced", description="Speed/accuracy preset.")
    engine: Literal["piv", "dis", "farneback"] | None = Field(
        None, description="Engine override (None: the preset's engine)."
    )
    window_px: int | None = Field(None, ge=8, description="Final interrogation window override, px.")
    use_predictor: bool = Field(True, description="Seed each pair with the previous pair's field.")


class StressModelConfig(_Strict):
    """Parameters of sigma = G eps + eta d(eps)/dt + zeta exp(-beta t) eps (paper defaults)."""

    G: float = Field(1.0, description="Elastic modulus (model units).")
    eta: float = Field(250.0, description="Viscosity, model units x s (the strain rate is per s).")
    zeta: float = Field(10.0, description="Active modulus amplitude (model units).")
    beta_per_s: float = Field(
        0.01, description="Decay rate of the active term, 1/s (exp(-beta t) with t in s since uncaging)."
    )
    tensor: bool = Field(
        False,
        description="Use the strain tensor: sigma_ij = (G + zeta e^(-beta t)) eps_ij + eta d(eps_ij)/dt with eps the "
        "accumulated Green-Lagrange tensor; activity = <sigma:sigma>. False: the scalar areal Hencky strain.",
    )


class MetricsConfig(_Strict):
    """Which metrics run and their numerical parameters."""

    strain_fit_k: int = Field(
        3, ge=3, le=15, description="Neighbourhood (k x k, k odd) of the gradient plane fit."
    )
    j_min: float = Field(0.05, gt=0, lt=1, description="det F at or below this is invalid (counted).")
    order: bool = Field(True, description="Compute cos2theta, q_abs and nematic_order.")
    anisotropy_floor: float = Field(
        1e-6, ge=0, description="Absolute lower bound of the anisotropy floor (strain; float32 roundoff of a PIV "
        "field is ~1e-8, PIV noise gives ~1e-4); the floor used is the "
        "larger of this and anisotropy_floor_noise_sd times the anisotropy of the measured PIV noise."
    )
    anisotropy_floor_noise_sd: float = Field(
        2.0, ge=0, description="Windows whose strain anisotropy is below this many noise scales (Rayleigh scale "
        "of the anisotropy that the measured PIV noise gives) have no direction (excluded, counted)."
    )
    intermittency: bool = Field(True, description="Compute the correlation-matrix kurtosis.")
    intermittency_field: Literal["accumulated", "step"] = Field(
        "accumulated", description="Strain field correlated: the accumulated areal Hencky field of each "
        "configuration (on the reference's material points, the paper's) or the per-step field."
    )
    intermittency_snr_min: float = Field(
        2.0, ge=0, description="A field whose spatial SD over the gel is below this many times its SD from the "
        "measured PIV noise has no correlation row (NaN, counted); 0 turns the check off."
    )
    intermittency_history_frames: int = Field(500, ge=2, description="Bounded history of strain fields.")
    boundary_strain: bool = Field(True, description="Segment the gel and compute boundary_hencky_cum.")
    segmentation_smooth_px: float = Field(
        8.0, gt=0, description="Gaussian sigma of the gel segmentation, px (wider than the texture)."
    )
    segmentation_min_contrast: float = Field(
        1.0, gt=0, description="Gel/background step needed, in SDs of the texture; lower it for a sparse network."
    )
    segmentation_edge: Literal["half_step", "threshold"] = Field(
        "half_step", description="Where the gel's edge is: halfway between the local gel and background levels "
        "(stays put as the gel brightens) or the threshold's edge (sessions 1-4)."
    )
    stress_model: StressModelConfig = Field(default_factory=StressModelConfig, description="Stress model.")
    stall_k_sd: float = Field(3.0, gt=0, description="Stall detection threshold in baseline SDs.")
    stall_m_frames: int = Field(3, ge=1, description="Consecutive frames above threshold to end the stall.")
    baseline_frames: int = Field(5, ge=2, description="Baseline frames when none precede uncaging.")
    events: list[Literal["stall_end", "detachment", "hourglass", "local_rupture", "global_rupture",
                         "partial_slip"]] | None = (
        Field(None, description="Event detectors to run (None: those the boundary allows).")
    )


    @model_validator(mode="after")
    def _odd_k(self) -> MetricsConfig:
        if self.strain_fit_k % 2 == 0:
            raise ValueError(f"metrics.strain_fit_k={self.strain_fit_k} must be odd (3, 5, 7, ...)")
        return self


class OutputsConfig(_Strict):
    """What the run writes."""

    hdf5: bool = Field(True, description="Write run.h5.")
    rerun: bool = Field(True, description="Write run.rrd.")
    rerun_image_downsample: int = Field(4, ge=1, le=64, description="Integer downsampling of logged frames.")
    rerun_serve: bool = Field(False, description="Also serve a live viewer (gRPC, 127.0.0.1 only).")
    rerun_serve_port: int = Field(9876, ge=1024, le=65535, description="Port of the live viewer server.")
    keep_frames: bool = Field(
        True, description="Store raw frames in run.h5 (/frames/image) so a run can be re-analysed."
    )
    frames_compression: Literal["lzf", "gzip", "none"] = Field(
        "gzip",
        description="Compression of /frames/image (with byte shuffle): gzip level 1 (every HDF5 tool reads it), "
        "lzf (faster, needs h5py's filter to read), none (see tools/bench_sinks.py).",
    )


class StreamConfig(_Strict):
    """Sockets and processes of the pipeline."""

    transport: Literal["ipc", "tcp"] = Field("ipc", description="ipc (default) or tcp on 127.0.0.1.")
    host: str = Field("127.0.0.1", description="Bind host for tcp; other than loopback must be explicit.")
    n_workers: int = Field(1, ge=1, le=64, description="PIV worker processes.")
    hwm_messages: int = Field(4, ge=1, le=1000, description="High-water mark in messages (a frame may be MiBs).")
    heartbeat_s: float = Field(1.0, gt=0, description="Heartbeat period.")
    peer_timeout_s: float = Field(10.0, gt=0, description="A peer silent this long is considered dead.")
    curve: bool | None = Field(
        None, description="CURVE-authenticate tcp sockets (None: on for tcp unless insecure; ipc needs none)."
    )
    keys_dir: Path | None = Field(
        None, description="Keys folder from `gelstream keys DIR`, for stages on several hosts (None: a run on one "
        "host makes ephemeral keys in its private run folder)."
    )
    insecure: bool = Field(
        False, description="Plain tcp without CURVE: any process that reaches the ports can talk to the run "
        "(a warning is printed)."
    )
    block_pairs: int = Field(
        10, ge=1, le=10_000, description="Consecutive pairs dealt to one worker; the first of each block runs "
        "without predictor, so the results are the same with 1 or N workers."
    )
    worker_credit: int = Field(2, ge=1, le=64, description="Pairs a worker may hold at once (prefetch).")
    join_wait_s: float = Field(
        2.0, ge=0, description="Once the first worker is ready, how long the source waits for n_workers of them "
        "before it deals the first pairs, s (so that the first blocks are shared out)."
    )
    result_timeout_s: float = Field(
        60.0, gt=0, description="A worker that holds pairs but returns none for this long (while its heartbeats "
        "go on) is stalled: its pairs go to others; it rejoins when it answers again."
    )
    gap_wait_s: float | None = Field(
        None, gt=0, description="How long the aggregator waits for a missing frame before it reports a gap and "
        "goes on, s (None: 2 x peer_timeout_s + 1, time for a dead worker's pairs to be re-sent)."
    )
    send_timeout_s: float | None = Field(
        None, gt=0, description="How long a stage waits for room to send a result or a frame before it gives "
        "the peer up, s (None: max(30, 3 x peer_timeout_s))."
    )
    start_up_s: float = Field(
        START_UP_S, gt=0, description="Time a source other than a folder watch may take to start (open a file, "
        "compile the simulator), s; workers and the aggregator wait this long plus 2 peer timeouts."
    )

    def gap_wait(self) -> float:
        """`gap_wait_s`, or its default 2 x `peer_timeout_s` + 1 s."""
        return float(self.gap_wait_s) if self.gap_wait_s is not None else 2 * self.peer_timeout_s + 1.0

    def send_timeout(self) -> float:
        """`send_timeout_s`, or its default max(30 s, 3 x `peer_timeout_s`)."""
        return float(self.send_timeout_s) if self.send_timeout_s is not None else max(30.0, 3 * self.peer_timeout_s)

    def aggregator_timeout(self) -> float:
        """Silence of the aggregator after which the source gives the run up, s (3 x `peer_timeout_s`)."""
        return 3 * self.peer_timeout_s

    @model_validator(mode="after")
    def _security(self) -> StreamConfig:
        if self.curve and self.insecure:
            raise ValueError("stream.curve=true and stream.insecure=true contradict each other: keep one")
        loopback = self.host in ("127.0.0.1", "localhost", "::1")
        if self.transport == "tcp" and not loopback and not self.insecure and self.keys_dir is None:
            raise ValueError(
                f"stream.host={self.host!r} binds beyond loopback: give stream.keys_dir (made with "
                "`gelstream keys DIR`, copied to every host) for CURVE, or set stream.insecure = true"
            )
        return self

    def uses_curve(self, transport: str | None = None) -> bool:
        """Whether this stream's tcp sockets are CURVE-authenticated (``transport`` overrides the scene's)."""
        if (transport or self.transport) != "tcp" or self.insecure:
            return False
        return self.curve is not False


class Scene(_Strict):
    """One experiment and how to analyse it."""

    schema_version: Literal[1] = Field(SCENE_SCHEMA_VERSION, description="Scene schema version.")
    name: str = Field("scene", description="Human-readable scene name.")
    description: str = Field("", description="Free text.")
    source: SourceConfig = Field(description="Where frames come from.")
    pixel_size_um: float = Field(1.0, gt=0, description="Pixel size in micrometres.")
    interval_s: float | None = Field(
        None, gt=0, description="Frame interval, s (None: from the file's metadata, else an error)."
    )
    uncaging_time_s: float | None = Field(
        None,
        ge=-MAX_TIME_S,
        le=MAX_TIME_S,
        description="Acquisition time of the UV flash, s from the first frame (None: found from the data, see "
        "uncaging_detect; t = 0 at the first frame when it is not found).",
    )
    uncaging_detect: Literal["auto", "flash", "off"] = Field(
        "auto",
        description="When uncaging_time_s is not given: auto finds the step up of source.uncaging_channel "
        "(a synthetic source with channels = 2 has one); flash finds a one-frame flash in the analysed "
        "channel; off keeps t = 0 at the first frame.",
    )
    boundary: BoundaryConfig = Field(default_factory=BoundaryConfig, description="Boundary condition.")
    roi: RoiConfig | None = Field(None, description="Region analysed (None: the whole frame).")
    piv: PivConfig = Field(default_factory=PivConfig, description="PIV settings.")
    metrics: MetricsConfig = Field(default_factory=MetricsConfig, description="Metrics settings.")
    outputs: OutputsConfig = Field(default_factory=OutputsConfig, description="Outputs.")
    stream: StreamConfig = Field(default_factory=StreamConfig, description="Sockets and processes.")

    @property
    def uncaging_offset_s(self) -> float:
        """The uncaging time the sources subtract, s (0 when it is to be found from the data)."""
        return float(self.uncaging_time_s) if self.uncaging_time_s is not None else 0.0

    def uncaging_method(self) -> Literal["scene", "channel", "flash", "none"]:
        """How t = 0 is set: the scene's time, the uncaging channel's step, a flash, or the first frame."""
        if self.uncaging_time_s is not None:
            return "scene"
        if self.uncaging_detect == "flash":
            return "flash"
        src = self.source
        has_channel = getattr(src, "uncaging_channel", None) is not None or getattr(src, "channels", 1) == 2
        return "channel" if self.uncaging_detect == "auto" and has_channel else "none"

    def first_contact_s(self) -> float:
        """How long workers and the aggregator wait for the source's first message, s.

        A folder watch may wait ``timeout_s`` for the microscope's first file before its source can
        start, so the others wait that long plus two peer timeouts; any other source starts within
        `START_UP_S`.
        """
        wait = float(self.source.timeout_s) if self.source.kind == "folder_watch" else 0.0
        return wait + 2 * self.stream.peer_timeout_s + self.stream.start_up_s

    def enabled_events(self) -> list[str]:
        """Event detectors this scene runs: a free scene runs no wall detector."""
        if self.metrics.events is not None:
            return list(self.metrics.events)
        events = ["stall_end", "local_rupture", "global_rupture"]
        if self.boundary.kind == "pinned":
            events += ["detachment", "hourglass"]
        return events


def check_scene_fits_frame(scene: Scene, shape: tuple[int, ...]) -> None:
    """Check the scene's ROI and walls against the frame size the source delivers.

    Raises
    ------
    ConfigError
        Naming the key, its value, the frame size and the fix (an ROI or a wall outside the frame would
        run to the end with an empty grid or a detector that can never fire).
    """
    height, width = int(shape[-2]), int(shape[-1])
    size = f"the frames are {width} px wide and {height} px high"
    roi = scene.roi
    if roi is not None:
        x1 = roi.x1_px if roi.x1_px is not None else width
        y1 = roi.y1_px if roi.y1_px is not None else height
        for key, value, limit in (("roi.x1_px", x1, width), ("roi.y1_px", y1, height)):
            if not 0 < value <= limit:
                raise ConfigError(f"{key}={value} is outside the frame ({size}): give a value in 1..{limit}")
        for key, lo, hi in (("roi.x0_px", roi.x0_px, x1), ("roi.y0_px", roi.y0_px, y1)):
            if not lo < hi:
                raise ConfigError(f"{key}={lo} must be below {key[:-5]}1_px={hi} ({size}): the ROI would be empty")
    b = scene.boundary
    if b.kind == "pinned":
        for key, value in (("boundary.left_wall_px", b.left_wall_px), ("boundary.right_wall_px", b.right_wall_px)):
            if not 0 <= float(value) <= width - 1:
                raise ConfigError(
                    f"{key}={value} is outside the frame ({size}): give a column in 0..{width - 1}, where the wall "
                    "is seen in the image"
                )


def _format_validation_error(err: ValidationError, origin: str) -> str:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"])
    if first["type"] == "extra_forbidden":
        return f"{origin}: unknown key '{loc}': remove it or check its spelling (see gelstream/scenes/*.toml)"
    return f"{origin}: {loc}: {first['msg']} (got {first.get('input')!r})"


def scene_from_dict(data: dict[str, Any], *, origin: str = "scene") -> Scene:
    """Validate a scene from a mapping.

    Parameters
    ----------
    data : dict
        The parsed TOML or JSON.
    origin : str
        Where it came from, for the error message.

    Returns
    -------
    Scene

    Raises
    ------
    ConfigError
        Naming the first bad key, its value and the fix.
    """
    try:
        return Scene.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err, origin)) from None


def load_scene(path: str | Path) -> Scene:
    """Load and validate a scene TOML file (or the ``.json`` a pipeline writes for its stages).

    Relative source paths are resolved against the TOML file's folder.

    Raises
    ------
    ConfigError
        If the file is missing, not TOML, or not a valid scene.
    """
    path = Path(path)
    fmt, parse, bad = (
        ("JSON", json.loads, json.JSONDecodeError) if path.suffix == ".json"
        else ("TOML", tomllib.loads, tomllib.TOMLDecodeError)
    )
    try:
        data = parse(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"scene file {path} does not exist: give the path of a .toml (or .json) scene") from None
    except bad as err:
        raise ConfigError(f"scene file {path} is not valid {fmt}: {err}") from None
    src = data.get("source")
    if isinstance(src, dict) and "path" in src and not Path(src["path"]).is_absolute():
        src["path"] = str((path.parent / src["path"]).resolve())
    return scene_from_dict(data, origin=str(path))


def builtin_scene_path(name: str) -> Path:
    """Path of a scene shipped in ``gelstream/scenes`` (e.g. ``'demo'``)."""
    from importlib.resources import files

    p = Path(str(files("gelstream") / "scenes" / f"{name}.toml"))
    if not p.exists():
        available = sorted(q.stem for q in p.parent.glob("*.toml"))
        raise ConfigError(f"scene name={name!r} is not built in: choose one of {available}")
    return p
