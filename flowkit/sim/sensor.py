"""Sensor models: a spinning lidar and a pinhole depth camera.

Both produce unit ray directions in the sensor frame (x forward, y left, z up)
and carry the noise model applied to the returned ranges.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np


@dataclass(frozen=True)
class SensorConfig:
    kind: str = "lidar"               # "lidar" (spinning) or "depth_camera" (pinhole)
    beams: int = 32                   # lidar: number of lasers
    fov: tuple = (-25.0, 15.0)        # lidar: vertical field of view, degrees (min, max elevation)
    azimuth_step: float = 0.2         # lidar: degrees between firings
    rate_hz: float = 10.0             # sweeps (frames) per second
    range_noise: float = 0.02         # sigma of Gaussian range noise, m (depth camera: at 1 m, grows with z^2)
    dropout: float = 0.02             # probability that a return is lost
    max_range: float = 120.0          # m
    min_range: float = 1.5            # m; closer returns (the ego vehicle itself) are discarded
    mount_height: float = 1.8         # sensor height above the ego frame origin, m
    width: int = 160                  # depth camera: pixels
    height: int = 120                 # depth camera: pixels
    hfov: float = 70.0                # depth camera: horizontal field of view, degrees
    tilt: float = 0.0                 # downward tilt of the sensor about its y axis, degrees
    elevations: tuple | None = None   # lidar: explicit beam elevations, degrees (overrides beams/fov spacing)
    # Effects of real lidar (all off by default; the mesh world draws them per sequence):
    range_noise_per_m: float = 0.0    # extra range sigma per metre of range
    grazing_dropout: float = 0.0      # loss probability of a return at grazing incidence (scales with (1 - cos)^2)
    dark_dropout: float = 0.0         # loss probability of a return from a dark surface at 50 m or more
    mixed_pixels: float = 0.0         # chance that a ray at a depth edge returns a range between both surfaces
    beam_bias: float = 0.0            # sigma of each beam's constant range offset (calibration), m
    beam_tilt: float = 0.0            # sigma of each beam's elevation error (calibration), degrees

    def __post_init__(self):
        if self.kind not in ("lidar", "depth_camera"):
            raise ValueError(f"sensor kind must be 'lidar' or 'depth_camera', got {self.kind!r}")
        if int(self.beams) < 1 or self.azimuth_step <= 0 or self.rate_hz <= 0:
            raise ValueError("sensor beams must be >= 1, azimuth_step and rate_hz > 0")
        if not 0.0 <= self.dropout < 1.0 or self.range_noise < 0:
            raise ValueError("sensor dropout must be in [0, 1) and range_noise >= 0")
        for name in ("grazing_dropout", "dark_dropout", "mixed_pixels"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"sensor {name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("range_noise_per_m", "beam_bias", "beam_tilt"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"sensor {name} must be >= 0, got {getattr(self, name)!r}")
        if not self.fov[0] < self.fov[1]:
            raise ValueError(f"sensor fov must be (min_deg, max_deg) with min < max, got {self.fov}")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError("sensor needs 0 <= min_range < max_range")
        if self.elevations is not None and len(self.elevations) != int(self.beams):
            raise ValueError(f"sensor elevations has {len(self.elevations)} angles but beams={self.beams}")

    @property
    def n_rays(self) -> int:
        if self.kind == "depth_camera":
            return self.width * self.height
        return self.beams * int(round(360.0 / self.azimuth_step))

    def directions(self) -> np.ndarray:
        """(n_rays, 3) float64 unit directions in the sensor frame."""
        d = self._untilted()
        if self.tilt:
            a = np.deg2rad(self.tilt)  # pitch down: rotate +x towards -z
            R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
            d = d @ R.T  # once per sensor
        return d

    def _untilted(self) -> np.ndarray:
        if self.kind == "depth_camera":
            return _pinhole_directions(self.width, self.height, self.hfov)
        if self.elevations is not None:
            elev = np.deg2rad(np.sort(np.asarray(self.elevations, float)))
        else:
            elev = np.deg2rad(np.linspace(self.fov[0], self.fov[1], int(self.beams)))
        n_az = int(round(360.0 / self.azimuth_step))
        az = np.deg2rad(np.arange(n_az) * (360.0 / n_az) - 180.0)
        el, a = np.meshgrid(elev, az, indexing="ij")
        ce = np.cos(el)
        return np.stack([ce * np.cos(a), ce * np.sin(a), np.sin(el)], axis=-1).reshape(-1, 3)


def _pinhole_directions(width: int, height: int, hfov_deg: float) -> np.ndarray:
    # Camera looks along +x with image u -> -y and v -> -z, so the frame stays z-up
    # and the same ground and flow code applies to both sensors.
    f = 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2)
    u = np.arange(width) + 0.5 - width / 2
    v = np.arange(height) + 0.5 - height / 2
    uu, vv = np.meshgrid(u, v)
    d = np.stack([np.full_like(uu, f), -uu, -vv], axis=-1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


# Velodyne VLP-32C beam elevations (degrees, from its datasheet): dense near the horizon, where
# distant objects are, sparse towards the ground and sky.
VLP32C_ELEVATIONS = (-25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0,
                     -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333,
                     1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0)

PRESETS = {
    # Velodyne VLP-16: +-15 deg, 16 beams; cheap, for unit tests.
    "vlp16": SensorConfig(beams=16, fov=(-15.0, 15.0), azimuth_step=0.4, max_range=100.0),
    # VLP-32C (each of AV2's two lidars): the default, with the real beam pattern.
    "vlp32": SensorConfig(elevations=VLP32C_ELEVATIONS),
    # 32 evenly spaced beams over the same field of view.
    "vlp32_uniform": SensorConfig(),
    # Argoverse 2 roof: two VLP-32C merged into one 64-beam sweep; the second pattern sits
    # 0.167 deg above the first, so the pair doubles the resolution near the horizon.
    "av2": SensorConfig(beams=64, elevations=tuple(sorted(VLP32C_ELEVATIONS + tuple(e + 0.167 for e in VLP32C_ELEVATIONS))),
                        azimuth_step=0.2, max_range=200.0),
    # HDL-64E-like (KITTI): 64 beams, about -24.8 to +2 deg.
    "hdl64": SensorConfig(beams=64, fov=(-24.8, 2.0), azimuth_step=0.17, max_range=120.0),
    # Ouster OS-1-128: 128 beams over 45 deg, 1024 columns.
    "os1_128": SensorConfig(beams=128, fov=(-22.5, 22.5), azimuth_step=360.0 / 1024, max_range=120.0),
    # VLS-128-like: 128 beams, -25 to +15 deg.
    "vls128": SensorConfig(beams=128, fov=(-25.0, 15.0), azimuth_step=0.2, max_range=200.0),
    # Small RGB-D style depth camera for tabletop scenes (noise grows with depth squared).
    # 160 x 120 at 15 Hz, mounted 1.3 m up and tilted 30 deg down at a table.
    "depth_camera": SensorConfig(kind="depth_camera", range_noise=0.0015, dropout=0.01, max_range=4.0,
                                 min_range=0.2, mount_height=1.3, rate_hz=15.0, tilt=30.0),
}

SENSOR_OPTIONS = {f.name for f in fields(SensorConfig)}


def realistic_effects(rng: np.random.Generator) -> dict:
    """Sensor effects drawn for one sequence of the mesh world (domain randomization)."""
    return {"range_noise": float(rng.uniform(0.01, 0.03)), "range_noise_per_m": float(rng.uniform(0.0, 4e-4)),
            "dropout": float(rng.uniform(0.01, 0.05)), "grazing_dropout": float(rng.uniform(0.1, 0.5)),
            "dark_dropout": float(rng.uniform(0.2, 0.6)), "mixed_pixels": float(rng.uniform(0.2, 0.6)),
            "beam_bias": float(rng.uniform(0.005, 0.02)), "beam_tilt": float(rng.uniform(0.02, 0.08))}


def make_sensor(sensor="vlp32", **overrides) -> SensorConfig:
    """A preset name or a SensorConfig, with field overrides (e.g. ``beams=64``)."""
    if isinstance(sensor, SensorConfig):
        base = sensor
    elif isinstance(sensor, str):
        if sensor not in PRESETS:
            raise ValueError(f"unknown sensor preset {sensor!r}; choose one of {sorted(PRESETS)} or pass a SensorConfig")
        base = PRESETS[sensor]
    else:
        raise TypeError(f"sensor must be a preset name or a SensorConfig, got {type(sensor).__name__}")
    if "fov" in overrides:
        overrides["fov"] = tuple(float(v) for v in overrides["fov"])
    if ("beams" in overrides or "fov" in overrides) and "elevations" not in overrides:
        overrides["elevations"] = None  # a new beam count or field of view means evenly spaced beams
    if overrides.get("elevations") is not None:
        overrides["elevations"] = tuple(float(v) for v in overrides["elevations"])
        overrides.setdefault("beams", len(overrides["elevations"]))
    return replace(base, **overrides) if overrides else base
