"""A Rerun recording (.rrd) of a mission: the fused map, every robot's path, camera and cells, and the metrics.

Open it with `rerun FILE.rrd` (the viewer ships in the rerun-sdk wheel). Entity paths (ENTITY_PATHS; `<robot>` is
the robot's name), all on the `mission_time` timeline (seconds, a duration):

  world                               AnnotationContext, static: global label k → its colour and
                                      "label k (xx % of cells)"; every view below `world` shares it
  world/fused/cells                   Points3D, deduplicated cell centres, class id = global label
  world/fused/top                     SegmentationImage, top view of the fused map, one pixel per (x, y) cell
  world/robots/<robot>/trajectory     LineStrips3D, the path so far
  world/robots/<robot>/camera         Image, sub-sampled RGB frames
  world/robots/<robot>/cells/own      Points3D by the robot's own topics (its own AnnotationContext, static)
  world/robots/<robot>/cells/team     Points3D by global labels (team labels, else the fused map's)
  metrics/<name>                      Scalars: cells_mapped, bytes_up, bytes_down, team_topics, ami (when given)

Colours come from eval/figures.py's label table, so fused.png and the recording agree. The fusion node logs to
one with MissionRecorder (`shoal-fuse --rerun PATH`); record_mission writes a finished mission in one call.
"""
from __future__ import annotations

import logging
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence
from urllib.parse import urlparse

import numpy as np
import rerun as rr
from matplotlib import colormaps
import rerun.blueprint as rrb

from eval.figures import label_colours, raster_grid, top_view
from eval.fusion import FusedMap
from train.snapshot import Snapshot

log = logging.getLogger("shoal.recording")

_TIMELINE = "mission_time"
WORLD = "world"
FUSED_CELLS, FUSED_TOP = "world/fused/cells", "world/fused/top"
_ROBOT = "world/robots/{robot}"
TRAJECTORY, CAMERA = _ROBOT + "/trajectory", _ROBOT + "/camera"
CELLS_OWN, CELLS_TEAM = _ROBOT + "/cells/own", _ROBOT + "/cells/team"
METRICS = ("cells_mapped", "bytes_up", "bytes_down", "team_topics", "ami")
_METRIC = "metrics/{name}"
ENTITY_PATHS = (WORLD, FUSED_CELLS, FUSED_TOP, TRAJECTORY, CAMERA, CELLS_OWN, CELLS_TEAM,
                *(_METRIC.format(name=m) for m in METRICS))
UNSEEN = 65535          # top-view pixel with no cell: transparent
_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"
_OWN_CMAP = "tab20b"     # a robot's own topics: a palette apart from the global labels'


@dataclass
class RobotTrack:
    """One robot's mission for the recording. own: its snapshot, or (cell_ids, coords, labels) by its own topics;
    team_labels (M,): global labels of own's cells (None: the snapshot's team labels, else the fused map's)."""
    name: str
    times: np.ndarray                                   # (N,) seconds
    positions: np.ndarray                               # (N, 3) metres
    images: list[tuple[float, np.ndarray]] = field(default_factory=list)   # sub-sampled (t, H×W×3 uint8)
    own: Snapshot | tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    team_labels: np.ndarray | None = None

    def own_cells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if isinstance(self.own, Snapshot):
            m = self.own.local_map
            return m.cell_ids, m.coords, m.labels()
        return self.own

    def team(self) -> np.ndarray | None:
        if self.team_labels is not None:
            return np.asarray(self.team_labels)
        return self.own.local_map.team_labels if isinstance(self.own, Snapshot) else None


def _track_from_frames(name: str, frames, own=None, team_labels=None, every: int = 10) -> RobotTrack:
    """A RobotTrack from data.types.Frame objects: camera positions from the poses, every `every`-th RGB image."""
    frames = list(frames)
    times = np.array([f.t for f in frames], float)
    positions = np.array([f.pose[:3, 3] for f in frames], float).reshape(-1, 3)
    images = [(f.t, f.rgb) for f in frames[::max(every, 1)] if f.rgb is not None]
    return RobotTrack(name, times, positions, images, own, team_labels)


def _as_fused_map(fused) -> FusedMap:
    """A FusedMap from anything with its fields (the node's tests hand in a namespace)."""
    if isinstance(fused, FusedMap):
        return fused
    return FusedMap(np.asarray(fused.cell_ids), np.asarray(fused.coords), np.asarray(fused.labels),
                    np.asarray(fused.robot), np.asarray(fused.weights), list(fused.robots), str(fused.method))


def _label_context(labels: np.ndarray, names: dict[int, str] | None = None) -> rr.AnnotationContext:
    """Global label → colour and "label k (xx % of cells)" (a given name replaces "label k"), plus UNSEEN."""
    ids, counts = np.unique(np.asarray(labels, np.int64), return_counts=True)
    keep = ids >= 0
    ids, share = ids[keep], counts[keep] / max(int(counts[keep].sum()), 1)
    names = names or {}
    colours = label_colours(ids)
    classes = [(int(k), f"{names.get(int(k), f'label {k}')} ({100 * s:.0f} % of cells)", tuple(int(v) for v in c))
               for k, s, c in zip(ids, share, colours)]
    return rr.AnnotationContext([*classes, (UNSEEN, "unseen", (0, 0, 0, 0))])


def class_ids(labels) -> np.ndarray:
    """Labels as Rerun class ids (uint16); no label (−1) → UNSEEN."""
    labels = np.asarray(labels, np.int64)
    return np.where(labels >= 0, labels, UNSEEN).astype(np.uint16)


def _own_context(robot: str, labels: np.ndarray) -> rr.AnnotationContext:
    cmap = colormaps[_OWN_CMAP]
    hue = lambda k: (k % 5) * 4 + (k // 5) % 4   # noqa: E731  (neighbouring topics in different hue groups)
    return rr.AnnotationContext([(int(k), f"{robot} topic {k}", tuple(int(255 * v) for v in cmap(hue(int(k)))[:3]))
                                 for k in np.unique(labels) if k >= 0])


def top_image(fused: FusedMap, cell_size: float) -> np.ndarray:
    """(rows, cols) uint16 class ids of the deduplicated map seen from above, north (+y) up; UNSEEN where empty."""
    d = fused.deduplicated()
    img = top_view(d.cell_ids, d.labels, cell_size, raster_grid(d.cell_ids, cell_size), d.weights)
    return np.flipud(class_ids(img))


def _default_blueprint(robots: Sequence[str], metrics: Sequence[str] = METRICS) -> rrb.Blueprint:
    """Tabs of 3-D views (the fused map and paths; each robot's cells by its own topics, by team labels) beside the
    fused top view, the cameras and one plot per metric; time follows the newest data (live, or a file's end)."""
    side = [rrb.Spatial2DView(origin=FUSED_TOP, name="fused map (top)")]
    if robots:
        side.append(rrb.Horizontal(*(rrb.Spatial2DView(origin=CAMERA.format(robot=r), name=f"{r} camera")
                                     for r in robots)))
    if metrics:
        whole = rrb.TimeAxis(view_range=rr.TimeRange(rr.TimeRangeBoundary.infinite(), rr.TimeRangeBoundary.infinite()))
        side.append(rrb.Grid(*(rrb.TimeSeriesView(origin=_METRIC.format(name=m), name=m, axis_x=whole)
                               for m in metrics), grid_columns=min(len(metrics), 3)))
    return rrb.Blueprint(rrb.Horizontal(rrb.Tabs(*_world_views(robots)), rrb.Vertical(*side), column_shares=[3, 2]),
                         rrb.TimePanel(timeline=_TIMELINE, play_state="following", state="collapsed"),
                         collapse_panels=True)


def _world_views(robots: Sequence[str]) -> list[rrb.Spatial3DView]:
    """The fused map with the paths (robots unknown, as at the node: everything in 3-D), then per robot its cells
    by its own topics and by team labels."""
    paths = [f"+ {TRAJECTORY.format(robot=r)}" for r in robots]
    fused = [f"+ {FUSED_CELLS}", *paths] if robots else [f"+ {WORLD}/**", f"- {FUSED_TOP}"]
    views = [rrb.Spatial3DView(origin=WORLD, contents=fused, name="fused map")]
    for r in robots:
        for what, path in (("own topics", CELLS_OWN), ("team labels", CELLS_TEAM)):
            views.append(rrb.Spatial3DView(origin=WORLD, name=f"{r} {what}", contents=[
                f"+ {path.format(robot=r)}", f"+ {TRAJECTORY.format(robot=r)}"]))
    return views


def _viewer_reachable(url: str = _VIEWER_URL, timeout_s: float = 0.3) -> bool:
    u = urlparse(url.replace("rerun+http", "http").replace("rerun://", "http://"))
    try:
        with socket.create_connection((u.hostname or "127.0.0.1", u.port or 9876), timeout=timeout_s):
            return True
    except OSError:
        return False


class MissionRecorder:
    """A recording stream saved to `path` (and, live, to a viewer at `url` when one answers); log, then close()."""

    def __init__(self, path: str | Path, robots: Sequence[str] = (), live: bool = False, url: str = _VIEWER_URL,
                 metrics: Sequence[str] = METRICS, application_id: str = "shoal"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(application_id)
        sinks = [rr.FileSink(str(self.path))]
        if live and _viewer_reachable(url):
            sinks.append(rr.GrpcSink(url))
        elif live:
            log.info("no Rerun viewer at %s: recording to %s only", url, self.path)
        self.rec.set_sinks(*sinks, default_blueprint=_default_blueprint(robots, metrics))
        self.rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.cell_size: float | None = None

    def at(self, t: float) -> None:
        self.rec.set_time(_TIMELINE, duration=float(t))

    def log_labels(self, labels: np.ndarray, names: dict[int, str] | None = None) -> None:
        """The one global-label context (static: a later call replaces it, shares updated)."""
        self.rec.log(WORLD, _label_context(labels, names), static=True)

    def log_fused(self, t: float, fused, cell_size: float, names: dict[int, str] | None = None) -> None:
        fused = _as_fused_map(fused)
        d = fused.deduplicated()
        self.log_labels(d.labels, names)
        self.at(t)
        self.rec.log(FUSED_CELLS, rr.Points3D(d.coords, class_ids=class_ids(d.labels), radii=0.4 * cell_size))
        if len(d.cell_ids):
            self.rec.log(FUSED_TOP, rr.SegmentationImage(top_image(fused, cell_size)))

    def log_metric(self, t: float, name: str, value: float) -> None:
        self.at(t)
        self.rec.log(_METRIC.format(name=name), rr.Scalars(float(value)))

    def log_series(self, series: dict[str, Sequence[tuple[float, float]]]) -> None:
        for name, points in series.items():
            for t, v in points:
                if v is not None and np.isfinite(v):
                    self.log_metric(t, name, v)

    def log_track(self, track: RobotTrack, fused: FusedMap | None, cell_size: float, steps: int = 50) -> None:
        self.log_trajectory(track, steps)
        for t, img in track.images:
            self.at(t)
            self.rec.log(CAMERA.format(robot=track.name), rr.Image(np.asarray(img, np.uint8)))
        self.log_cells(track, fused, cell_size)

    def log_trajectory(self, track: RobotTrack, steps: int) -> None:
        """The path so far at up to `steps` times (the last one: all of it)."""
        n = len(track.times)
        for i in sorted({int(round(v)) for v in np.linspace(1, n, min(steps, n))}) if n else ():
            self.at(track.times[i - 1])
            self.rec.log(TRAJECTORY.format(robot=track.name), rr.LineStrips3D([track.positions[:i]]))

    def log_cells(self, track: RobotTrack, fused: FusedMap | None, cell_size: float) -> None:
        own = track.own_cells()
        if own is None:
            return
        ids, coords, labels = (np.asarray(a) for a in own)
        self.at(track.times[-1] if len(track.times) else 0.0)
        path = CELLS_OWN.format(robot=track.name)
        self.rec.log(path, _own_context(track.name, labels), static=True)
        self.rec.log(path, rr.Points3D(coords, class_ids=class_ids(labels), radii=0.4 * cell_size))
        team = track.team()
        if team is None and fused is not None:
            coords, team = _robot_in_fused(fused, track.name)
        if team is not None:
            self.rec.log(CELLS_TEAM.format(robot=track.name), rr.Points3D(coords, class_ids=class_ids(team),
                                                                          radii=0.4 * cell_size))

    def close(self) -> None:
        """Flush and close the file (its footer is written here)."""
        self.rec.flush()
        self.rec.disconnect()


def _robot_in_fused(fused: FusedMap, robot: str) -> tuple[np.ndarray, np.ndarray | None]:
    """A robot's cells as the fused map labels them (before deduplication)."""
    if robot not in fused.robots:
        return np.zeros((0, 3)), None
    keep = np.asarray(fused.robot) == fused.robots.index(robot)
    return fused.coords[keep], fused.labels[keep]


def record_mission(path: str | Path, robots: Sequence[RobotTrack], fused, cell_size: float,
                   series: dict[str, Sequence[tuple[float, float]]] | None = None,
                   label_names: dict[int, str] | None = None, live: bool = False,
                   t_fused: float | None = None) -> Path:
    """Write a finished mission to `path` (.rrd); the fused map at t_fused (default: the last robot time)."""
    fused = _as_fused_map(fused)
    rec = MissionRecorder(path, [r.name for r in robots], live=live, metrics=[m for m in METRICS if m in (series or {})]
                          + sorted(set(series or {}) - set(METRICS)))
    try:
        ends = [float(r.times[-1]) for r in robots if len(r.times)]
        rec.log_fused(t_fused if t_fused is not None else max(ends, default=0.0), fused, cell_size, label_names)
        for track in robots:
            rec.log_track(track, fused, cell_size)
        rec.log_series(series or {})
    finally:
        rec.close()
    return rec.path


def _read_store(path: str | Path):
    """A saved recording's chunk store, read with rerun's own reader (also a file without footer: a killed node)."""
    from rerun.chunk import RrdReader
    reader = RrdReader(str(path))
    try:
        return reader.store()
    except RuntimeError:
        return reader.stream().collect()


def recorded_entities(path: str | Path) -> dict[str, set[str]]:
    """Entity path → its components ('Points3D:class_ids', …) in a saved recording."""
    out: dict[str, set[str]] = {}
    for col in _read_store(path).schema().component_columns():
        out.setdefault(col.entity_path.lstrip("/"), set()).add(col.component)
    return out


def recorded_classes(path: str | Path, entity: str = WORLD) -> dict[int, tuple[str, tuple[int, int, int]]]:
    """The newest AnnotationContext at `entity` in a saved recording: class id → (label, RGB)."""
    rows = []
    for chunk in _read_store(path).stream():
        rb = chunk.to_record_batch()
        if chunk.entity_path.lstrip("/") == entity and "AnnotationContext:context" in rb.schema.names:
            rows += rb.column("AnnotationContext:context").to_pylist()
    info = [c["class_description"]["info"] for c in rows[-1][-1]] if rows else []   # row → batch → context
    return {i["id"]: (i["label"], tuple(int(i["color"]) >> s & 255 for s in (24, 16, 8))) for i in info}
