"""`npslam export`: a run's object map (class, position, covariance, posterior) in the formats other tools read.

- csv: one row per object (`object, label, x, y, z, cov_xx .. cov_zz, n_measurements, p_false, p_<class>`);
- json: strict JSON (no NaN) with the frame, the run's method and provenance, one record per object;
- ply: an ASCII PLY point per object (open3d, CloudCompare, MeshLab read it), coloured by class (the report's
  palette): the label as an index into the classes, which the header's comments list;
- ellipsoids: an ASCII PLY triangle mesh (`objects.ellipsoids.ply`), per object the ellipsoid of its position's
  covariance at 95 % (chi-square, 3 degrees of freedom; flat for planar maps), in its class's colour;
- mcap: one ROS 2 `vision_msgs/msg/Detection3DArray` (Humble) at the recording's final stamp, frame `map`.

The positions and covariances are in the map frame (m, m^2), as objects.parquet has them. Library code:
it raises the project's errors and prints nothing. The file is written beside its target under a temporary
name and renamed into place at the end; an existing file is kept unless `force`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from npslam_cli.errors import ConfigError, InputError, OutputError
from npslam_cli.io.artifacts import COV_COLUMNS, read_map
from npslam_cli.stage import EXPORTED, check_output, read_manifest, sha256, upstream_inputs, write_atomic

FORMATS = ("csv", "json", "ply", "mcap", "ellipsoids")
DEFAULT_NAMES = {"ellipsoids": "objects.ellipsoids.ply"}
ELLIPSOID_P = 0.95  # the probability inside each ellipsoid
SPHERE_RINGS, SPHERE_SEGMENTS = 8, 16
FRAME_ID = "map"
TOPIC = "/objects"
DETECTIONS = "vision_msgs/msg/Detection3DArray"
MAP_STAGES = ("fbf-init", "optimize")
_PSD_TOL = 1e-9  # relative: eigenvalues above -tol * the largest are rounding



@dataclass
class ObjectMap:
    """A run's objects as export writes them: `objects` has the CSV's columns, in its order."""

    objects: pd.DataFrame
    classes: list[str]
    method: str
    stamp: float  # the recording's final stamp (s): the map after the whole log
    provenance: dict[str, Any] = field(default_factory=dict)
    frame_id: str = FRAME_ID

    def covariances(self) -> np.ndarray:
        """(K, 3, 3) covariance matrices from the cov_* columns."""
        return _matrices(self.objects[list(COV_COLUMNS)].to_numpy(dtype=float))


def _matrices(c: np.ndarray) -> np.ndarray:
    xx, xy, xz, yy, yz, zz = c.T
    return np.stack([np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], -2)


def read_object_map(run: Path) -> ObjectMap:
    """The object map of an fbf-init or optimize output folder (read and validated by io.artifacts.read_map)."""
    run = Path(run)
    if not run.is_dir():
        raise InputError(run, "not a folder (expected an fbf-init or optimize output)")
    manifest = read_manifest(run)
    if manifest is not None and manifest["stage"] not in MAP_STAGES:
        raise InputError(run / "manifest.json", f"a {manifest['stage']} output, not an fbf-init or optimize output "
                         "(export one of the optimize-* or fbf folders)")
    result = read_map(run)
    objs = result.objects
    path = run / "objects.parquet"
    missing = [c for c in COV_COLUMNS if c not in objs.columns]
    if missing:
        raise InputError(path, f"no column(s) {', '.join(missing)}: a map written before npslam kept object "
                         "covariances (rerun optimize or fbf-init)")
    classes = [str(c)[2:] for c in objs.columns if str(c).startswith("p_") and c != "p_false"]
    unknown = ~objs["label"].isin(classes)
    if unknown.any():
        row = int(np.flatnonzero(unknown.to_numpy())[0])
        raise InputError(path, f"row {row}, column label: {objs['label'].iloc[row]!r} has no p_<class> column")
    cov = _matrices(objs[list(COV_COLUMNS)].to_numpy(dtype=float))
    if len(cov):
        eig = np.linalg.eigvalsh(cov)
        bad = eig[:, 0] < -_PSD_TOL * np.maximum(np.abs(eig).max(axis=1), 1e-300)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise InputError(path, f"row {row} (object {int(objs['object'].iloc[row])}): cov_xx .. cov_zz is not a "
                             f"positive semi-definite covariance (eigenvalue {eig[row, 0]:.3g} m^2)")
    cols = ["object", "label", "x", "y", "z", *COV_COLUMNS, "n_measurements", "p_false", *(f"p_{c}" for c in classes)]
    stamps = result.poses["stamp"].to_numpy(dtype=float)
    prov: dict[str, Any] = {"objects_sha256": sha256(path)}
    if manifest is not None:
        prov.update({k: manifest[k] for k in ("stage", "npslam_version", "log") if k in manifest})
        prov["config"] = manifest.get("config", {})
    return ObjectMap(objs[cols].reset_index(drop=True), classes, result.method, float(stamps.max()), prov)


# --- the formats ------------------------------------------------------------------------------------------

def to_csv(m: ObjectMap, path: Path) -> None:
    """One row per object, floats written to round-trip exactly."""
    m.objects.to_csv(path, index=False, lineterminator="\n")


def _finite(v: Any) -> float | None:
    return float(v) if math.isfinite(float(v)) else None


def json_document(m: ObjectMap, run: Path | None = None) -> dict[str, Any]:
    """The JSON export as a dict (no NaN: a missing number is None)."""
    cov = m.covariances()
    objects = []
    for n, r in enumerate(m.objects.to_dict("records")):
        objects.append({
            "object": int(r["object"]), "label": str(r["label"]),
            "position": [_finite(r["x"]), _finite(r["y"]), _finite(r["z"])],
            "covariance": [[_finite(v) for v in line] for line in cov[n].tolist()],
            "n_measurements": int(r["n_measurements"]), "p_false": _finite(r["p_false"]),
            "p_class": {c: _finite(r[f"p_{c}"]) for c in m.classes},
        })
    doc: dict[str, Any] = {"frame_id": m.frame_id, "stamp": m.stamp, "method": m.method, "classes": m.classes,
                           "units": {"position": "m", "covariance": "m^2"}, "provenance": dict(m.provenance),
                           "objects": objects}
    if run is not None:
        doc["provenance"]["run"] = str(run)
    return doc


def to_json(m: ObjectMap, path: Path, run: Path | None = None) -> None:
    """Strict JSON (allow_nan=False): frame, stamp, method, classes, provenance and one record per object."""
    path.write_text(json.dumps(json_document(m, run), indent=2, allow_nan=False) + "\n")


def ply_properties(m: ObjectMap) -> list[tuple[str, str]]:
    """(PLY type, name) of each vertex property, in order; p_class_<i> is the posterior of classes[i]."""
    props = [("double", "x"), ("double", "y"), ("double", "z"), ("int", "object"), ("int", "label")]
    props += [("double", c) for c in COV_COLUMNS]
    props += [("int", "n_measurements"), ("double", "p_false")]
    props += [("double", f"p_class_{i}") for i in range(len(m.classes))]
    return props + [("uchar", "red"), ("uchar", "green"), ("uchar", "blue")]


def class_rgb(m: ObjectMap) -> np.ndarray:
    """(K, 3) uint8 colour of each object's class: the report's palette (reporting.palette)."""
    from npslam_cli.reporting.palette import class_color

    rgb = [class_color(m.classes, str(label)) for label in m.objects["label"]]
    return np.round(np.asarray(rgb, dtype=float).reshape(-1, 3) * 255).astype(np.uint8)


def to_ply(m: ObjectMap, path: Path) -> None:
    """ASCII PLY: one vertex per object; `label` indexes the `comment class <i> <name>` lines."""
    props = ply_properties(m)
    head = ["ply", "format ascii 1.0", f"comment npslam object map, frame_id {m.frame_id}, method {m.method}, "
            f"stamp {m.stamp!r}", "comment label is an index into the classes below; p_class_<i> is p(classes[i])"]
    head += [f"comment class {i} {c}" for i, c in enumerate(m.classes)]
    head += [f"element vertex {len(m.objects)}"] + [f"property {t} {n}" for t, n in props] + ["end_header"]
    o = m.objects
    index = {c: i for i, c in enumerate(m.classes)}
    cols: list[list[str]] = [
        [repr(float(v)) for v in o["x"]], [repr(float(v)) for v in o["y"]], [repr(float(v)) for v in o["z"]],
        [str(int(v)) for v in o["object"]], [str(index[str(v)]) for v in o["label"]],
    ]
    cols += [[repr(float(v)) for v in o[c]] for c in COV_COLUMNS]
    cols += [[str(int(v)) for v in o["n_measurements"]], [repr(float(v)) for v in o["p_false"]]]
    cols += [[repr(float(v)) for v in o[f"p_{c}"]] for c in m.classes]
    cols += [[str(int(v)) for v in ch] for ch in class_rgb(m).T]
    lines = [" ".join(vals) for vals in zip(*cols, strict=True)] if len(o) else []
    path.write_text("\n".join(head + lines) + "\n")


def _unit_sphere() -> tuple[np.ndarray, np.ndarray]:
    """A UV sphere: (V, 3) vertices (poles first and last) and (F, 3) triangles, outward."""
    theta = np.linspace(0, np.pi, SPHERE_RINGS + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, SPHERE_SEGMENTS, endpoint=False)
    ring = np.stack([np.outer(np.sin(theta), np.cos(phi)), np.outer(np.sin(theta), np.sin(phi)),
                     np.outer(np.cos(theta), np.ones_like(phi))], -1).reshape(-1, 3)
    verts = np.vstack([[0, 0, 1], ring, [0, 0, -1]])
    n, S = len(theta), SPHERE_SEGMENTS
    faces = [[0, 1 + j, 1 + (j + 1) % S] for j in range(S)]
    for i in range(n - 1):
        a, b = 1 + i * S, 1 + (i + 1) * S
        for j in range(S):
            k = (j + 1) % S
            faces += [[a + j, b + j, b + k], [a + j, b + k, a + k]]
    last, top = len(verts) - 1, 1 + (n - 1) * S
    faces += [[top + j, last, top + (j + 1) % S] for j in range(S)]
    return verts, np.asarray(faces)


def to_ellipsoids(m: ObjectMap, path: Path) -> None:
    """ASCII PLY mesh: per object the ELLIPSOID_P ellipsoid of its covariance (axes along its eigenvectors,
    half-lengths sqrt(chi2 * eigenvalue)), coloured by class; `comment object <i> <id> <label>` lines name them."""
    from scipy.stats import chi2

    sphere, tri = _unit_sphere()
    scale = float(chi2.ppf(ELLIPSOID_P, 3))
    covs, rgb = m.covariances(), class_rgb(m)
    xyz = m.objects[["x", "y", "z"]].to_numpy(dtype=float)
    verts, faces = [], []
    for k in range(len(xyz)):
        w, V = np.linalg.eigh(covs[k])
        axes = V * np.sqrt(scale * np.clip(w, 0.0, None))
        verts.append(sphere @ axes.T + xyz[k])
        faces.append(tri + k * len(sphere))
    head = ["ply", "format ascii 1.0", f"comment npslam object covariances ({ELLIPSOID_P:.0%} ellipsoids), frame_id "
            f"{m.frame_id}, method {m.method}, {len(sphere)} vertices per object"]
    head += [f"comment object {k} {int(o)} {lab}" for k, (o, lab) in enumerate(zip(m.objects["object"], m.objects["label"],
                                                                                   strict=True))]
    n_v, n_f = len(xyz) * len(sphere), len(xyz) * len(tri)
    head += [f"element vertex {n_v}", "property double x", "property double y", "property double z",
             "property uchar red", "property uchar green", "property uchar blue", f"element face {n_f}",
             "property list uchar int vertex_indices", "end_header"]
    lines = [f"{p[0]!r} {p[1]!r} {p[2]!r} {c[0]} {c[1]} {c[2]}" for k in range(len(xyz)) for p, c in
             zip(verts[k].tolist(), [rgb[k]] * len(sphere), strict=True)]
    lines += [f"3 {a} {b} {c}" for f in faces for a, b, c in f.tolist()]
    path.write_text("\n".join(head + lines) + "\n")


def detection_array(m: ObjectMap) -> dict[str, Any]:
    """The map as a vision_msgs/Detection3DArray message (a dict for the encoder): per object a Detection3D
    whose bbox centre is its position (identity orientation, size 0: npslam estimates no extent), results[0] its
    class (class_id = label, score = 1 - p_false) with the position's covariance in the pose's 6x6 (x, y, z
    block; the rotation, which is not estimated, 0), and id the object id."""
    from npslam_cli.io import cdr

    sec, nsec = cdr.stamp(m.stamp)
    header = {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": m.frame_id}
    ident = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    cov6 = np.zeros((len(m.objects), 6, 6))
    cov6[:, :3, :3] = m.covariances()
    dets = []
    for n, r in enumerate(m.objects.to_dict("records")):
        pose = {"position": {"x": float(r["x"]), "y": float(r["y"]), "z": float(r["z"])}, "orientation": ident}
        dets.append({"header": header, "id": str(int(r["object"])),
                     "results": [{"hypothesis": {"class_id": str(r["label"]), "score": 1.0 - float(r["p_false"])},
                                  "pose": {"pose": pose, "covariance": cov6[n].ravel().tolist()}}],
                     "bbox": {"center": pose, "size": {"x": 0.0, "y": 0.0, "z": 0.0}}})
    return {"header": header, "detections": dets}


def to_mcap(m: ObjectMap, path: Path) -> None:
    """One Detection3DArray on TOPIC at the recording's final stamp (log time = header stamp)."""
    from npslam_cli.io import cdr
    from npslam_cli.io.mcap import Writer

    sec, nsec = cdr.stamp(m.stamp)
    with open(path, "wb") as f:
        w = Writer(f)
        w.write(TOPIC, DETECTIONS, detection_array(m), sec * 1_000_000_000 + nsec)
        w.finish()


# --- the command ------------------------------------------------------------------------------------------

def resolve_format(fmt: str | None, out: Path | None) -> str:
    """The format asked for, else the one `out`'s extension names."""
    if fmt is None:
        ext = out.suffix.lstrip(".").lower() if out is not None else ""
        if ext not in FORMATS:
            raise ConfigError(f"--format: give one of {', '.join(FORMATS)} (or an --out file ending in one)")
        return ext
    if fmt.lower() not in FORMATS:
        raise ConfigError(f"--format: {fmt!r} is not one of {', '.join(FORMATS)}")
    return fmt.lower()


WRITERS: dict[str, Callable[[ObjectMap, Path], None]] = {"csv": to_csv, "ply": to_ply, "mcap": to_mcap,
                                                        "ellipsoids": to_ellipsoids}


def _check_not_an_artifact_file(target: Path) -> None:
    """Refuse replacing a file of any stage's artifact (a folder with a manifest.json), --force or not: exporting
    one map must not destroy another run (only earlier exports, `EXPORTED`, may be replaced)."""
    real = Path(os.path.realpath(target))
    if (real.exists() or target.is_symlink()) and not EXPORTED.fullmatch(real.name) \
            and (real.parent / "manifest.json").is_file():
        raise OutputError(target, f"is a file of the artifact in {real.parent}: npslam never replaces an "
                                  "artifact's file, --force or not; export to another path")


def export(run: Path, fmt: str | None = None, out: Path | None = None, force: bool = False) -> tuple[Path, ObjectMap]:
    """`npslam export`: the object map of `run` as `fmt` (csv | json | ply | mcap; default: from `out`'s
    extension) in `out` (default RUN/objects.<fmt>). Returns the file written and the map."""
    run = Path(run)
    kind = resolve_format(fmt, out)
    target = Path(out) if out is not None else run / DEFAULT_NAMES.get(kind, f"objects.{kind}")
    # every file of the run is an input (never replaced, --force or not), and so is whatever its manifest lists
    # (the log, the fbf-init it started from, theirs in turn); earlier exports are not
    inputs = sorted(f for f in run.iterdir() if f.is_file() and not EXPORTED.fullmatch(f.name)) if run.is_dir() else []
    inputs += [p for p in upstream_inputs(run) if p not in inputs]
    check_output(target, inputs, force)  # before reading anything: a mistake costs nothing
    _check_not_an_artifact_file(target)
    m = read_object_map(run)
    if kind == "json":
        rel = Path(os.path.relpath(os.path.abspath(run), os.path.abspath(target.parent)))
        write_atomic(target, inputs, force, lambda p: to_json(m, p, rel))
    else:
        write_atomic(target, inputs, force, lambda p: WRITERS[kind](m, p))
    return target, m
