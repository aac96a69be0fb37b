"""The evaluation's views: the flight's own frames rolled to northward gaze (the training
locations), and the unseen grid rendered in the flight's simulated world, with the cache of
rendered views (`homing-eval --view-cache`) and the checks that the renderer still draws what
the flight saw."""

from __future__ import annotations

import itertools
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from homing.deploy.conventions import enu_from_ned, wrap_angle
from homing.deploy.formats.learning_flight import Flight, FlightError
from homing.deploy.lens import LensModel
from homing.deploy.unwarp import FrameError, Unwarper, to_gray
from homing.train.evaluate import (
    EvaluationError,
    Predictions,
    predict,
    render_batches,
    roll_to_north,
)
from homing.train.model import BearingNet

FloatArray = NDArray[np.float64]


def northward_vehicle_yaw_rad(lens: LensModel) -> float:
    """The vehicle yaw whose camera gaze is north (the mounting offset undone)."""
    return float(wrap_angle(-math.radians(lens.yaw_offset_deg)))



def flight_dataset(flight: Flight, exclude_radius_m: float):
    """The flight's frames unwarped with its own calibration, as `homing-train` does
    (PanoramaDataset.from_flight); the locations within the radius of the nest left out."""
    from homing.deploy.dataset import DatasetError, PanoramaDataset

    try:
        return PanoramaDataset.from_flight(flight, exclude_radius_m=exclude_radius_m)
    except (DatasetError, FrameError, FlightError) as e:
        raise EvaluationError(str(e)) from None



def north_views(data) -> tuple[NDArray[np.uint8], FloatArray]:
    """A dataset's panoramas each rolled by whole degrees to the gaze nearest north
    (evaluate.roll_to_north), and the exact gaze yaw after the roll."""
    from homing.deploy.conventions import gaze_yaw_rad

    panos, gazes = [], []
    for pano, yaw in zip(data.panoramas, data.yaws_rad, strict=True):
        rolled, gaze = roll_to_north(pano, float(gaze_yaw_rad(yaw, data.mount_offset_rad)))
        panos.append(rolled)
        gazes.append(gaze)
    return np.stack(panos), np.array(gazes)



def training_predictions(model: BearingNet, flight: Flight, batch_size: int,
                         exclude_radius_m: float) -> Predictions:
    """The flight's own frames, unwarped as for training and rolled to northward gaze."""
    data = flight_dataset(flight, exclude_radius_m)
    panos, gazes = north_views(data)
    out = predict(model, panos, batch_size)
    return Predictions(data.positions_ned_m, gazes, out, flight.meta.nest_ned_m)



def camera_height_m(flight: Flight) -> float:
    """The flight's camera height above the terrain (the simulator records it), else 1.89 m."""
    from homing.sitl.render import DEFAULT_HEIGHT_M

    value = flight.meta.vehicle.get("height_above_terrain_m", DEFAULT_HEIGHT_M)
    if not (isinstance(value, int | float) and value > 0):
        raise EvaluationError(f"{flight.folder / 'meta.json'}: vehicle.height_above_terrain_m "
                              f"must be a positive number, got {value!r}")
    return float(value)



def view_renderer(world: Any, lens: LensModel, origin_enu_m: tuple[float, float], views: str,
                  height_m: float, conditions: str = "clear"
                  ) -> Callable[[float, float], NDArray[np.uint8]]:
    """render(north_m, east_m) -> uint8 panorama at northward gaze (local NED position),
    under the field `conditions` (a preset or file): panoramas get the light and wind, raw
    views also the sensor effects (seeded by the view's number)."""
    from homing.sitl.conditions import load_conditions
    from homing.sitl.render import CameraPose, Renderer

    renderer = Renderer(world, lens, conditions=load_conditions(conditions))
    yaw = northward_vehicle_yaw_rad(lens)
    unwarp = Unwarper(lens) if views == "raw" else None
    count = itertools.count()

    def render(north_m: float, east_m: float) -> NDArray[np.uint8]:
        east, north = np.asarray(enu_from_ned([north_m, east_m])) + np.asarray(origin_enu_m)
        pose = CameraPose(float(east), float(north), yaw, height_m)
        if unwarp is None:
            return renderer.panorama(pose)
        return unwarp(to_gray(renderer.raw(pose, frame_index=next(count))))

    return render



def renderer_source_hash() -> str:
    """Hash of the simulator code that renders (the homing.sitl modules the renderer loads):
    a world file fixes the scene, not how this version of the code draws it."""
    import hashlib

    import homing.sitl.render  # noqa: F401  (loads what it depends on)

    h = hashlib.sha256()
    for name in sorted(m for m in sys.modules if m.startswith("homing.sitl.")):
        path = getattr(sys.modules[name], "__file__", None)
        if path:
            h.update(name.encode() + Path(path).read_bytes())
    return h.hexdigest()[:16]



def flight_render_mismatch(world: Any, flight: Flight, height_m: float) -> float:
    """Mean absolute difference (grey levels) between the flight's first frame and the same
    pose rendered now. Near 0 when the flight was made by this renderer; a few levels mean the
    renderer changed since, and training and evaluation views then differ."""
    from homing.sitl.render import CameraPose, Renderer

    if flight.meta.origin_enu_m is None or len(flight) == 0:
        return float("nan")
    pose = flight.poses[0]
    east, north = np.asarray(enu_from_ned([pose.north_m, pose.east_m])) + np.asarray(
        flight.meta.origin_enu_m)
    recorded = flight.meta.camera.get("conditions")  # a flight rendered under conditions
    if recorded is not None:
        from homing.sitl.conditions import conditions_from_dict

        recorded = conditions_from_dict(recorded, f"{flight.folder / 'meta.json'}: camera")
    now = Renderer(world, flight.meta.lens, conditions=recorded).raw(
        CameraPose(float(east), float(north), pose.yaw_rad, height_m),
        time_s=float(pose.t_s))
    then = flight.frame(0)
    if then.shape != now.shape:
        then = then if then.ndim == now.ndim else to_gray(then)
        now = to_gray(now)
    return float(np.mean(np.abs(then.astype(np.int16) - now.astype(np.int16))))



def views_cache_key(world: Any, lens: LensModel, origin_enu_m: tuple[float, float],
                    height_m: float, views: str, positions_ned_m: FloatArray,
                    conditions: str = "clear") -> str:
    """What decides the rendered evaluation views, hashed: the world, the lens, where the
    flight's frame sits in the world, the camera height, the render path and the positions."""
    import hashlib

    from homing.deploy.formats.calib import calibration_hash

    h = hashlib.sha256()
    h.update(renderer_source_hash().encode())
    h.update(json.dumps(world.to_dict(), sort_keys=True).encode())
    h.update(json.dumps([calibration_hash(lens), list(origin_enu_m), height_m, views]).encode())
    h.update(np.ascontiguousarray(positions_ned_m, dtype=np.float64).tobytes())
    if conditions != "clear":  # (so that the keys of clear views stay what they were)
        from homing.sitl.conditions import load_conditions

        h.update(json.dumps(load_conditions(conditions).to_dict(), sort_keys=True).encode())
    return h.hexdigest()[:20]



def cached_batches(cache_path: Path, make_render: Callable[[], Callable[[float, float],
                   NDArray[np.uint8]]], positions: FloatArray, batch_size: int,
                   keep: list[int], kept: dict[int, NDArray[np.uint8]],
                   progress: Callable[[int], None] | None):
    """Batches of views from a cache file (uint8 .npy, memory-mapped), rendering and writing
    it first when it is missing; the file appears only once complete."""
    from numpy.lib.format import open_memmap

    if cache_path.exists():
        views = np.load(cache_path, mmap_mode="r")
        if views.shape[0] != len(positions) or views.dtype != np.uint8:
            raise EvaluationError(f"{cache_path}: holds {views.shape} {views.dtype} views, "
                                  f"expected {len(positions)} uint8 ones; delete it")
        for i in keep:
            kept[i] = np.array(views[i])
        for start in range(0, len(positions), batch_size):
            if progress is not None:
                progress(min(batch_size, len(positions) - start))
            yield np.array(views[start:start + batch_size])  # a writable copy for torch
        return
    cache_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache_path.with_name(f".{cache_path.stem}.partial.npy")
    mm = None
    start = 0
    for batch in render_batches(make_render(), positions, batch_size, keep, kept, progress):
        if mm is None:
            mm = open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(len(positions),
                                                                    *batch.shape[1:]))
        mm[start:start + len(batch)] = batch
        start += len(batch)
        yield batch
    if mm is not None:
        mm.flush()
        del mm
        tmp.replace(cache_path)
