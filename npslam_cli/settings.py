"""The settings of every stage: one pydantic model per section of the config (simulate, optimize and its
noise, report, ingest, imports, run) and the whole (`NpslamConfig`), each field with its default, its
bounds and the description `npslam config --dump` prints. `npslam_cli.config` reads, merges and writes them."""

from __future__ import annotations

import math
import re
from typing import Any, ClassVar, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

# The methods, named once: `optimize.method`, `run.methods` and a sweep spec's `methods` take these, in
# the order tables and figures list them (baselines first, then np-graph, then the bound).
Method = Literal["ol", "r-slam", "nn", "mu2016", "np-graph", "oracle"]
METHOD_NAMES: tuple[Method, ...] = get_args(Method)


# bounds on every noise sigma (m or rad) a config or dataset.json gives: variances in [1e-10, 1e6], as io.checks
# bounds a measurement's covariance (beyond them the solver's covariances overflow or become singular)
SIGMA_MIN, SIGMA_MAX = 1e-5, 1e3


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SimulateConfig(_Section):
    """The paper's simulation (docs/method.md, 'The paper's simulation') and the other presets.

    A preset's own defaults (`PRESET_DEFAULTS`) replace the fields the user did not set; which
    fields a preset uses is in its generator's docstring (`npslam_cli.sources.simulate.simulate_*`).
    """

    PRESET_DEFAULTS: ClassVar[dict[str, dict[str, Any]]] = {
        # three laps of the office loop (32.34 m), dead reckoning drifting ~1.4 m RMS (seeds 0-9)
        "aliasing": {"n_poses": 970, "odom_sigma_xy": 0.015, "odom_sigma_theta": 0.0075, "meas_sigma": 0.1,
                     "p_detect": 0.9, "p_confuse": 0.1, "p_false_positive": 0.1, "fp_score_max": 0.4},
        # a hand-held RGB-D camera, two laps of a room (SE(3), per-measurement cov; meas_sigma at 1 m range)
        "office3d": {"n_poses": 560, "step": 0.05, "odom_sigma_xy": 0.005, "odom_sigma_theta": 0.004, "meas_sigma": 0.03,
                     "max_range": 4.0, "fov_deg": 60.0, "p_detect": 0.9},
        # the noise the authors add to their file (main_simulation.m)
        "mu2016": {"odom_sigma_xy": 0.02, "odom_sigma_theta": 0.01, "meas_sigma": 0.1},
    }

    preset: Literal["paper", "hard", "aliasing", "tiles", "mu2016", "office3d"] = "paper"
    seed: int = Field(0, ge=0, description="random seed (numpy's generators take non-negative seeds)")
    n_classes: int = Field(5, ge=1)
    objects_per_class: int = Field(3, ge=1)
    area: float = Field(10.0, gt=0, le=1e5, description="side of the square area (m; coordinates are bounded to ±1e6 m)")
    min_object_separation: float = Field(1.0, ge=0, description="objects are at least this far apart (m)")
    n_poses: int = Field(850, ge=2)
    step: float = Field(0.1, gt=0, description="distance between poses (m)")
    # these three go into dataset.json, whose schema needs them positive (a zero sigma is a singular noise model)
    odom_sigma_xy: float = Field(0.02, ge=SIGMA_MIN, le=SIGMA_MAX, description="odometry noise per step (m)")
    odom_sigma_theta: float = Field(0.01, ge=SIGMA_MIN, le=SIGMA_MAX, description="odometry noise per step (rad)")
    max_range: float = Field(4.5, gt=0)
    fov_deg: float = Field(70.0, gt=0, le=360)
    meas_sigma: float = Field(0.1, ge=SIGMA_MIN, le=SIGMA_MAX, description="position measurement noise (m)")
    p_detect: float = Field(0.95, ge=0, le=1, description="chance a visible object is detected")
    # hard and aliasing presets only
    p_confuse: float = Field(0.15, ge=0, le=1, description="chance a label is replaced (hard, aliasing)")
    p_false_positive: float = Field(0.08, ge=0, le=1, description="false detections per frame (hard, aliasing)")
    fp_score_max: float = Field(0.4, ge=0, le=1, description="false positives score below this (hard, aliasing)")
    tiles: int = Field(1, ge=1, description="tiles preset: paper scenes visited one after the other")
    # a log that lies about its noise (every preset): drawn at a multiple of what dataset.json states
    meas_noise_scale: float = Field(1.0, gt=0, le=100, description="true / stated measurement noise: detections are "
                                    "drawn with meas_sigma times this, dataset.json states meas_sigma")
    odom_noise_scale: float = Field(1.0, gt=0, le=100, description="true / stated odometry noise (both sigmas)")
    detection_offset: int = Field(0, ge=-50, le=50, description="frames between a detection's pose and the frame it "
                                  "is logged at (a clock offset between detector and odometry; 0 = none)")
    measurement: Literal["position", "bearing"] = Field(
        "position", description="what a detection measures: its position (a depth sensor), or its bearing alone (a "
        "camera without depth: the ray's direction, drawn with bearing_sigma_deg about the true one; every preset)")
    bearing_sigma_deg: float = Field(1.0, gt=0, le=45, description="bearing noise (deg), measurement=bearing")
    source: str | None = Field(None, description="mu2016 preset: the folder holding simulation.mat, or the file "
                               "(default: ../shared/data/mu2016_simulation beside the current folder or the repo)")

    @model_validator(mode="after")
    def _preset_defaults(self) -> SimulateConfig:
        for name, value in self.PRESET_DEFAULTS.get(self.preset, {}).items():
            if name not in self.model_fields_set:
                setattr(self, name, value)
        # a step beyond the rows' spacing is no path over the area (and the path to sample grows with
        # n_poses * step / area: a 1e5 m step ran for minutes)
        if self.step > self.area / 8.0:
            raise ValueError(f"simulate.step {self.step:g} m is longer than the rows' spacing, area/8 = {self.area / 8.0:g} m "
                             "(lower step, or enlarge area)")
        return self


class NoiseConfig(_Section):
    """Noise sigmas used by the solver when the log does not give them."""

    odom_sigma_xy: float | None = Field(None, ge=SIGMA_MIN, le=SIGMA_MAX, description="default: the log's dataset.json")
    odom_sigma_theta: float | None = Field(None, ge=SIGMA_MIN, le=SIGMA_MAX)
    meas_sigma: float | None = Field(None, ge=SIGMA_MIN, le=SIGMA_MAX, description="used when a measurement has no cov")
    prior_sigma: float = Field(1e-3, ge=SIGMA_MIN, le=SIGMA_MAX, description="prior on the first pose")
    estimate: bool = Field(True, description="np-graph: estimate the measurement noise (per class) and the odometry "
                           "noise from the data, the stated values (above, else dataset.json) as the starting point; "
                           "false: trust the stated noise")
    orders: Literal["auto", "both", "forward"] = Field("auto", description="np-graph: search the log in time order and "
                                                       "played backwards, keep the answer of higher evidence (auto: when "
                                                       "the noise estimated is above the stated; docs/method.md \"Two orders\")")
    estimate_bound: float = Field(10.0, gt=1, description="an estimate is kept within this factor of the stated sigma "
                                  "(one that reaches it is reported)")
    look_error: bool = Field(True, description="np-graph: estimate an error that the detections of one pass over an "
                             "object share (the same partial view) from the differences between passes, and weigh "
                             "each pass by its mean in the graph (docs/method.md, \"The error a pass shares\")")
    max_frame_offset: int = Field(3, ge=0, le=30, description="np-graph: look for a constant offset of up to this "
                                  "many frames between a detection's frame and the pose it was seen from (a clock "
                                  "error between detector and odometry) and attach each detection to its pose, with "
                                  "optimize.noise.estimate; 0: never (docs/method.md, \"A clock error between detections and poses\")")


class BearingConfig(_Section):
    """Bearing logs (boxes without depth): the rays placed by triangulation before any method runs
    (npslam_cli.core.bearings, docs/method.md "Bearings")."""

    gap: int = Field(5, ge=1, description="frames without a ray that end a track")
    gate_sigma: float = Field(4.0, gt=0, description="a ray joins a track within this many angular sigmas of the track's "
                              "prediction (plus its allowance)")
    near: float = Field(0.3, gt=0, description="the nearest an object is (m; a one-ray track's parallax allowance)")
    min_rays: int = Field(3, ge=2, description="rays a track needs to be placed")
    min_parallax_deg: float = Field(2.0, ge=0, description="angle a track's rays must span to be placed (deg)")
    max_depth_ratio: float = Field(0.25, gt=0, description="placed when its depth's sigma is at most this x its depth")
    consistency: float = Field(0.999, gt=0, lt=1, description="chi-square probability a placed track's rays fit a point")
    view_sigma: float = Field(0.15, ge=0, description="a box centre is off its object's by this x the object's size")
    size_prior: bool = Field(False, description="a weak range from each box's size and its class's (core.size_prior)")
    size_prior_sigma: float = Field(0.5, gt=0, description="the size prior's range sigma, a fraction of the range")


class OptimizeConfig(_Section):
    """The nonparametric pose graph and its baselines (docs/method.md). fbf-init reads `noise` and the class
    prior (`alpha_*`, `soft_counts`) too."""

    method: Method = "np-graph"
    dp_concentration: float = Field(1.0, gt=0, description="beta, the DP/CRP concentration")
    dp_extent: float = Field(150.0, gt=0, description="np-graph scales dp_concentration by A / dp_extent, A the map's extent (m², 3D m³)")
    alpha_false: float = Field(0.5, gt=0, description="Dirichlet prior on label 0 (no object)")
    alpha_class: float = Field(0.1, gt=0, description="Dirichlet prior on each real label")
    soft_counts: bool = Field(True, description="score q adds q to its label and 1-q to label 0")
    gate_chi2: float = Field(0.999, gt=0, lt=1, description="chi-square gate probability")
    one_detection_per_frame: bool = Field(
        True, description="an object makes at most one detection per frame (mutual exclusion)"
    )
    pass_gap: int = Field(10, ge=1, description="frames without a detection that end a pass over an object (a tracklet)")
    chunk_frames: int = Field(20, ge=1, description="frames added to the incremental graph (ISAM2) per update")
    decide_every: int = Field(1, ge=1, description="decide the ready tracklets every this many updates (each decision "
                              "round reads joint marginals from ISAM2; on long logs that is the main cost)")
    closure_log_odds: float = Field(4.6, gt=0, description="a tracklet-to-object choice is taken only when every "
                                    "hypothesis within this log posterior ratio of the best agrees with it (4.6 = 100:1)")
    max_defer: int = Field(150, ge=0, description="frames a tracklet may wait for a clear decision; then it is a new object")
    class_gate: float = Field(1e-3, gt=0, lt=1, description="skip objects whose class evidence ratio for a tracklet "
                              "is below this (candidates of another class)")
    p_detect: float | None = Field(None, gt=0, lt=1, description="chance an object in range and field of view is detected "
                                   "in a frame (default: dataset.json sensor.p_detect; without it no negative evidence): a "
                                   "loop closure that leaves a mapped object in view undetected, or puts a new one where "
                                   "earlier frames looked and saw nothing, is that much less likely (planar logs)")
    undo_p: float = Field(1e-4, ge=0, lt=1, description="after each batch solve, a pass (tracklet) whose mean misses its "
                          "object at this significance is detached and decided again (0: decisions are never undone)")
    local_sigma: float = Field(0.05, ge=0, description="local noise of a tracklet-object pairing beyond their means' (m)")
    isam_extra_steps: int = Field(0, ge=0, description="extra ISAM2 iterations after a chunk with loop closures")
    merge_gate: float = Field(0.9999, gt=0, lt=1, description="chi-square gate on two objects' marginals for a merge")
    base_margin: float = Field(1.0, ge=0, description="margin around the mapped area for p0 (m)")
    tau: float = Field(0.5, gt=0, lt=1, description="drop objects whose p(label 0) exceeds tau")
    min_measurements: int = Field(3, ge=1, description="drop objects with fewer measurements (m_min): a detection or two "
                                  "alone is weak evidence of an object, and they are what a detection swap leaves behind")
    max_iters: int = Field(10, ge=1, description="np-graph iterations: 0 FbF, 1 tracklets, 2 incremental, then "
                           "batch refinement until no assignment changes")
    max_sweeps: int = Field(20, ge=1, description="association sweeps per iteration")
    robust_kernel: Literal["cauchy", "huber", "dcs", "gemanmcclure"] = "gemanmcclure"
    robust_k: float = Field(3.0, gt=0, description="robust kernel parameter (r-slam)")
    lm_max_iterations: int = Field(100, ge=1)
    mu2016_rounds: int = Field(5, ge=1, description="mu2016: association rounds, each a backward sweep and one batch solve")
    mu2016_dp_alpha: float = Field(0.9, gt=0, description="mu2016: a detection joins the best object when "
                                   "exp(-4 d^2) * count(label) exceeds this (DP_alpha), else starts a new one")
    mu2016_fp_thre: int = Field(0, ge=0, description="mu2016: only objects with more detections than this enter the solve")
    noise: NoiseConfig = Field(default_factory=NoiseConfig)
    bearing: BearingConfig = Field(default_factory=BearingConfig)


class ReportConfig(_Section):
    """Metrics and figures."""

    match_gate: float = Field(0.5, gt=0, description="object matching gate (m)")
    rpe_delta: int | float = Field(10, gt=0, description="RPE step, in rpe_unit (an integer for frames)")
    rpe_unit: Literal["frames", "m", "deg", "rad"] = Field(
        "frames", description="unit of rpe_delta, as evo's --delta_unit: frames, m travelled, deg or rad turned")
    align: Literal["always", "auto", "none"] = Field(
        "always", description="align the estimate to the ground truth before ATE and object matching (Umeyama, "
                              "SE(2) planar / SE(3)): always (evo's --align), auto (only when their frames differ), none")

    @model_validator(mode="after")
    def _whole_frames(self) -> ReportConfig:
        if self.rpe_unit == "frames" and float(self.rpe_delta) != int(self.rpe_delta):
            raise ValueError(f"report.rpe_delta {self.rpe_delta} is not a whole number of frames")
        if self.rpe_unit == "frames":
            self.rpe_delta = int(self.rpe_delta)
        return self


# the keywords of ingest settings that otherwise name a file (see IngestConfig.FILE_SETTINGS)
ODOMETRY_SOURCES = ("rgbd", "groundtruth", "recording", "drifted")
INTRINSICS_PRESETS = ("tum-fr1", "tum-fr2", "tum-fr3")
CLASS_MAPS = ("coco80", "coco91")


_NUMBERS = re.compile(r"\s*[-+0-9.eE]+(\s*,\s*[-+0-9.eE]+)+\s*")  # fx,fy,cx,cy


class IngestConfig(_Section):
    """detect-ingest: RGB-D boxes to centroid measurements (docs/method.md, 'The real-world experiment')."""

    # settings that name a file unless they hold one of these keywords (or numbers): in a config file they are
    # relative to the file's folder, and a stage's config.yaml writes them relative to its own folder
    FILE_SETTINGS: ClassVar[dict[str, tuple[str, ...]]] = {
        "detections": (), "intrinsics": INTRINSICS_PRESETS, "groundtruth": (), "groundtruth_objects": (),
        "odometry": ODOMETRY_SOURCES, "classes": CLASS_MAPS, "detector": ()}

    format: str | None = Field(None, description="recording format (default: detected): tum | 7scenes | ros2-mcap | rosbag (a ROS 1 "
                                                   ".bag or a rosbag2 folder) | yolo-boxes | oaslam-json (boxes without "
                                                   "depth: a bearing log, sources.ingest.boxes)")
    detections: str | None = Field(None, description="detection log: a folder of per-frame .txt, COCO .json or "
                                   ".csv/.parquet (default: found in the recording's folder)")
    intrinsics: str | None = Field(None, description="fx,fy,cx,cy | tum-fr1/2/3 | a YAML/JSON file (default: the "
                                   "recording's CameraInfo, or intrinsics.yaml in its folder)")
    groundtruth: str | None = Field(None, description="TUM ground-truth trajectory (T_world_cam)")
    groundtruth_objects: str | None = Field(
        None, description="ground-truth objects, in the ground-truth trajectory's frame: cuboid rows "
                          "'x y z yaw sx sy sz' (label: ingest.label) or a CSV/Parquet table object,label,x,y,z")
    detections_format: str | None = Field(
        None, description="yolo-txt | cubeslam-txt | coco-json | table (default: detected)")
    classes: str = Field("coco80", description="class-id names: coco80 (darknet order), coco91 (COCO ids) or a file "
                         "(also the detector's classes, in its output order)")
    detector: str | None = Field(None, description="ONNX detector run on the colour images (YOLOX, YOLOv5 or YOLOv8 "
                                 "head) instead of reading a detection log; its boxes go to detections.json beside the log")
    detector_sha256: str | None = Field(None, description="the detector file's sha256: written by detect-ingest, "
                                        "checked when given")
    detector_score: float = Field(0.35, ge=0, le=1, description="detector: keep boxes scored at least this")
    detector_nms: float = Field(0.45, gt=0, le=1, description="detector: per-class non-maximum suppression IoU")
    color_camera: str = Field("auto", description="where the colour boxes lie in the depth image: registered (the "
                              "same pixels), kinect-v1 (colour fx=fy=525, cx=319.5, cy=239.5 beside the depth "
                              "camera), fx,fy,cx,cy, or auto (the recording's: 7-Scenes kinect-v1, else registered)")
    color_baseline: float = Field(-0.025, description="the depth camera's x in the colour camera's frame (m), for "
                                  "an unregistered colour camera")
    label: str = Field("object", description="the label of detections whose format has no class column")
    depth_scale: float = Field(5000.0, gt=0, description="16-bit depth units per meter (TUM: 5000)")
    sync_tolerance: float = Field(0.02, gt=0, description="RGB-depth (and detection) time association tolerance (s)")
    gt_tolerance: float = Field(0.1, ge=0, description="ground truth may be this far beyond a frame's time (s)")
    box_margin: float = Field(0.1, ge=0, lt=0.5, description="shrink each box by this fraction of its size per side")
    min_depth: float = Field(0.3, ge=0, description="ignore depth below (m)")
    max_depth: float = Field(6.0, gt=0, description="ignore depth beyond (m)")
    voxel_size: float = Field(0.02, gt=0, description="voxel downsampling before the filters (m)")
    outlier_neighbors: int = Field(20, ge=1, description="statistical outlier removal: neighbours")
    outlier_std_ratio: float = Field(2.0, gt=0, description="statistical outlier removal: std ratio")
    dbscan_eps: float = Field(0.06, gt=0, description="DBSCAN radius (m); the largest cluster is the object")
    dbscan_min_points: int = Field(8, ge=1)
    min_points: int = Field(30, ge=1, description="drop a detection with fewer points left (after the filters)")
    min_score: float = Field(0.0, ge=0, le=1, description="drop detections scored below")
    center_offset: float = Field(1.0, ge=0, description="push the surface centroid back along the ray by this x half "
                                 "the cloud's lateral radius (0 = plain centroid)")
    centroid_sigma: float = Field(0.02, ge=SIGMA_MIN, le=SIGMA_MAX,
                                  description="centroid noise (m), isotropic, of a point-sized object")
    centroid_sigma_size: float = Field(0.08, ge=0, description="centroid noise per meter of the object's size (the "
                                       "box's diagonal at its depth), added in quadrature: partial views move the "
                                       "centroid of a large object more; 0 = centroid_sigma alone")
    odometry: str | None = Field(None, description="TUM file | rgbd | groundtruth | recording | drifted:SEED (the "
                                 "ground truth with drift drawn on it, ingest.drift_end m at the end: "
                                 "sources.ingest.drift) (default: the recording's own, else rgbd)")
    drift_end: float = Field(0.4, gt=0, description="--odometry drifted:SEED: the drift at the end (m)")
    pixel_sigma: float = Field(2.0, ge=0, description="a box-only recording's bearings: the noise of a box centre "
                               "(pixels), added in quadrature to box_sigma_fraction of the box's diagonal")
    box_sigma_fraction: float = Field(0.05, ge=0, description="a box centre's noise per pixel of the box's diagonal")
    odom_sigma_xy: float = Field(0.02, ge=SIGMA_MIN, le=SIGMA_MAX, description="odometry noise per frame written to dataset.json (m)")
    odom_sigma_theta: float = Field(0.02, ge=SIGMA_MIN, le=SIGMA_MAX, description="(rad)")
    rgbd_max_depth_diff: float = Field(0.07, gt=0, description="open3d RGB-D odometry: max depth difference (m)")
    rgbd_downscale: int = Field(2, ge=1, le=8, description="RGB-D odometry on images downscaled by this factor")
    rgbd_iterations: tuple[int, ...] = Field((10, 5, 3), min_length=1, description="RGB-D odometry: Gauss-Newton "
                                             "iterations per pyramid level, finest first")
    rgbd_features: int = Field(1000, ge=50, description="ORB features per image for the PnP initial guess")
    workers: int = Field(0, ge=0, description="workers over frames: forked processes on Linux, threads elsewhere (0 = one per core)")
    topics: dict[str, str] = Field(default_factory=dict, description="MCAP topics by role (color, depth, "
                                   "camera_info, detections, odometry); default: found by message type")


class ImportConfig(_Section):
    """`npslam import`: a 3D detection table (stamp, label, score, x, y, z [, cov]) in the sensor frame and the
    body's trajectory to a measurement log (npslam_cli/sources/table_import.py)."""

    trajectory_format: Literal["tum", "kitti", "euroc", "bag"] | None = Field(
        None, description="default: from the file (a .bag, rosbag2 folder or .mcap is a bag, .csv EuRoC, 12 numbers a "
                          "row KITTI, else TUM)")
    trajectory_topic: str | None = Field(None, description="the bag's pose topic (PoseStamped, PoseWithCovarianceStamped, "
                                         "TransformStamped or Odometry; default: the only one)")
    groundtruth_format: Literal["tum", "kitti", "euroc", "bag"] | None = Field(None, description="as trajectory_format")
    groundtruth_topic: str | None = Field(None, description="as trajectory_topic, for the ground truth")
    sensor_to_body: tuple[float, float, float, float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0), description="T_body_sensor: x, y, z (m), qx, qy, qz, qw, the sensor's pose "
        "on the body whose trajectory is given (a list, or comma-separated)")
    frame_id: str = Field("base_link", description="the body frame's name (dataset.json frame_id)")
    sync_tolerance: float = Field(0.02, ge=0, description="a detection stamp may be this far beyond the trajectory (s)")
    min_score: float = Field(0.0, ge=0, le=1, description="drop detections scored below")
    meas_sigma: float = Field(0.1, gt=0, description="position noise of detections without a covariance (m)")
    odom_sigma_xy: float = Field(0.02, gt=0, description="odometry noise per frame written to dataset.json (m)")
    odom_sigma_theta: float = Field(0.02, gt=0, description="(rad)")

    @field_validator("sensor_to_body", mode="before")
    @classmethod
    def _split(cls, value: Any) -> Any:
        return [float(v) for v in value.split(",")] if isinstance(value, str) else value

    @field_validator("sensor_to_body")
    @classmethod
    def _unit(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        norm = sum(v * v for v in value[3:]) ** 0.5
        if not all(math.isfinite(v) for v in value) or abs(norm - 1.0) > 0.01:
            raise ValueError(f"x, y, z, qx, qy, qz, qw with a unit quaternion (its norm is {norm:.6g})")
        return value


class RunConfig(_Section):
    """`npslam run`: the methods compared (the oracle only where the log has the truth)."""

    methods: tuple[Method, ...] = Field(METHOD_NAMES, min_length=1, description="methods to run, in this order (a list, "
                                        "or comma-separated: ol,np-graph)")

    @field_validator("methods", mode="before")
    @classmethod
    def _split(cls, value: Any) -> Any:
        return [m.strip() for m in value.split(",") if m.strip()] if isinstance(value, str) else value

    @field_validator("methods")
    @classmethod
    def _once(cls, methods: tuple[Method, ...]) -> tuple[Method, ...]:
        twice = sorted({m for m in methods if methods.count(m) > 1})
        if twice:
            raise ValueError(f"each method once ({', '.join(twice)} is named more than once)")
        return methods


class NpslamConfig(_Section):
    """The root settings model: one section per stage."""

    simulate: SimulateConfig = Field(default_factory=SimulateConfig)
    optimize: OptimizeConfig = Field(default_factory=OptimizeConfig)
    report: ReportConfig = Field(default_factory=ReportConfig)
    ingest: IngestConfig = Field(default_factory=IngestConfig)
    imports: ImportConfig = Field(default_factory=ImportConfig)
    run: RunConfig = Field(default_factory=RunConfig)
