"""Typed settings of the simulated world, with defaults a reader can check against the hardware.

Every number with a physical meaning carries its unit in its name. The noise models are documented
in sim/README.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace


@dataclass(frozen=True)
class DepthNoise:
    """RealSense D435i-like depth errors, applied to the rendered (perfect) depth."""

    enabled: bool = True
    subpixel_px: float = 0.08
    """Stereo matching error (RMS disparity, pixels); with the baseline and focal length it gives the
    axial error sigma_z = z^2 * subpixel / (f * baseline), which grows with the square of distance."""
    baseline_m: float = 0.050
    depth_focal_px: float = 430.0
    """Focal length of the depth imagers at 848x480 (87 deg horizontal field of view)."""
    correlated_fraction: float = 0.5
    """Share of the axial noise that is spatially smooth (blobs of about 16 px) rather than per pixel."""
    dropout_fraction: float = 0.01
    """Pixels missing at random (reported as 0)."""
    min_range_m: float = 0.105
    max_range_m: float = 3.0
    edge_jump_m: float = 0.04
    """Depth step between neighbours that counts as an object edge."""
    flying_pixel_probability: float = 0.5
    """Chance that a pixel on an edge takes a value between the foreground and background."""
    occlusion_band: bool = True
    """Invalidate the strip beside a near object that only one imager sees (the left side, as on a D435)."""


@dataclass(frozen=True)
class CalibrationError:
    """Error between the camera pose the robot believes and the true one (sampled once per world)."""

    enabled: bool = True
    pan_tilt_offset_std_rad: float = math.radians(0.5)
    extrinsic_rotation_std_rad: float = math.radians(0.5)
    extrinsic_translation_std_m: float = 0.003


@dataclass(frozen=True)
class BaseCameraConfig:
    width_px: int = 640
    height_px: int = 480
    vfov_deg: float = 42.5
    """D435i colour: 69.4 x 42.5 deg at its native 16:9. At 4:3 (640x480) the same optics give 55.1 x 42.5 deg
    with square pixels; 848x480 gives the full 69.4 deg."""
    near_m: float = 0.05
    far_m: float = 5.0
    depth: DepthNoise = field(default_factory=DepthNoise)
    calibration: CalibrationError = field(default_factory=CalibrationError)
    color_noise_std: float = 2.0
    """Sensor noise, in 8-bit levels."""


@dataclass(frozen=True)
class TipCameraConfig:
    width_px: int = 320
    height_px: int = 240
    hfov_deg: float = 100.0
    """A small wide-angle analog camera (pinhole model; lens distortion not simulated)."""
    rate_hz: float = 30.0
    near_m: float = 0.004
    far_m: float = 3.0
    noise_std: float = 6.0
    """Analog sensor noise, in 8-bit levels."""
    chroma_noise_std: float = 3.0
    blur_px: float = 0.6
    """Gaussian blur sigma: an analog link carries less detail than its pixel count."""
    render_scale: float = 0.5
    """The tip view is rendered at this fraction of its size and upsampled before the sensor model: pybullet's
    CPU renderer is fill-bound (27 ms at 320x240, 14 ms at 160x120 here) and the 30 Hz servo loop must keep up
    with simulated time. The analog camera's own blur hides most of the difference."""


@dataclass(frozen=True)
class Lighting:
    """Scene light. ``intensity`` multiplies the key light: 1x is the lab's 190 lux, 13x and 20x as in the paper."""

    intensity: float = 1.0
    direction: tuple[float, float, float] = (-0.4, -1.0, 1.2)
    """Towards the light, world frame."""
    ambient: float = 0.55
    diffuse: float = 0.45
    specular: float = 0.08
    auto_exposure_max_reduction: float = 4.0
    """Auto exposure can darken the image by at most this factor; brighter light saturates."""
    exposes_first: float = 0.0
    """How far the camera shortens its exposure for a key light above 1x before its pixels clip
    (``sim.sensors.exposed_lighting``): 0 clips first, then darkens by at most ``auto_exposure_max_reduction``, so
    the lit side washes out; 1 brings the lit side back to its 1x level, keeping its colour, and the shade darkens."""


@dataclass(frozen=True)
class RowConfig:
    """A high-tunnel row of tomato plants on the robot's left (+y)."""

    n_plants: int = 3
    plant_spacing_m: float = 0.40
    stem_offset_from_camera_m: float = 0.43
    """Distance along +y from the base camera to the stems."""
    plant_x_offset_m: float = -0.14
    """Shift of the middle plant along the row relative to the camera, towards the arm."""
    stem_height_m: float = 1.4
    trusses_per_plant: tuple[int, int] = (3, 5)
    berries_per_truss: tuple[int, int] = (2, 4)
    """Small clusters, like the paper's lab setup (an artificial plant with berries placed in it); the
    ``high_tunnel`` scene has full cherry-tomato trusses of 4-8."""
    berry_diameter_m: tuple[float, float] = (0.020, 0.030)
    berry_spacing_diameters: float = 1.4
    """Distance between consecutive berries along the rachis, in diameters (cherry-tomato trusses: 3-4 cm)."""
    berry_side_offset_diameters: float = 0.5
    """Berries alternate left and right of the rachis by this much."""
    pedicel_length_m: tuple[float, float] = (0.012, 0.020)
    """From the rachis to the top of a berry (cherry-tomato pedicels with their knuckle: 1-2 cm)."""
    ripe_probability: float = 0.55
    berry_elongation: tuple[float, float] = (1.0, 1.0)
    """Range of each berry's height over its width (its vertical semi-axis over ``radius_m``), drawn per berry from a
    stream of the world's seed of its own: 1 a sphere, above 1 an oval (plum and grape types), below 1 flattened.
    Drawn only: a berry's collision shape, and what the scorer and the pipeline take it for, stay the sphere of its
    radius. The harvest scenes keep spheres; ``detector dataset --berry-shapes`` renders training data with shapes."""
    calyx_probability: float = 0.0
    """Share of berries drawn with a calyx (green sepals where the pedicel joins; drawn only, no collision). The
    harvest scenes have none yet (their measured figures predate it); the detector's training data has them."""
    periphery_fraction: float = 0.6
    target_distance_m: tuple[float, float] = (0.30, 0.45)
    """Distance from the base camera to truss centres, as in the paper's tests."""
    leaves_per_plant: tuple[int, int] = (13, 17)
    leaflets_per_leaf: tuple[int, int] = (7, 9)


@dataclass(frozen=True)
class SceneConfig:
    name: str = "base"
    description: str = "Lab-like row: three artificial plants with small berry clusters, 1x light."
    row: RowConfig = field(default_factory=RowConfig)
    lighting: Lighting = field(default_factory=Lighting)
    base_camera: BaseCameraConfig = field(default_factory=BaseCameraConfig)
    tip_camera: TipCameraConfig = field(default_factory=TipCameraConfig)
    physics_rate_hz: float = 240.0
    leaf_hold_force_n: float = 0.08
    """Force at which a leaf's attachment yields, letting it be pushed aside (and spring back)."""
    berry_surfaces: bool = True
    """Both cameras paint the berries as glossy spheres (``sim.surfaces``), as the detector's training renders
    do; False shows the renderer's flat-lit facets, as before 2026-12-18 (twenty-first session)."""


_BASE = SceneConfig()

SCENES: dict[str, SceneConfig] = {
    "base": _BASE,
    "light_13x": replace(
        _BASE, name="light_13x", description="Studio lights at 13x.", lighting=Lighting(intensity=13.0)
    ),
    "light_20x": replace(
        _BASE, name="light_20x", description="Studio lights at 20x.", lighting=Lighting(intensity=20.0)
    ),
    "light_20x_exposed": replace(
        _BASE,
        name="light_20x_exposed",
        description="Studio lights at 20x, through cameras that expose for them before their pixels clip.",
        lighting=Lighting(intensity=20.0, exposes_first=1.0),
    ),
    "dense": replace(
        _BASE,
        name="dense",
        description="Denser canopy: more leaves, more berries under it.",
        row=replace(_BASE.row, leaves_per_plant=(18, 24), periphery_fraction=0.4),
    ),
    "high_tunnel": replace(
        _BASE,
        name="high_tunnel",
        description="Real cherry-tomato trusses of 4-8 berries, peduncles close to the fruit.",
        row=replace(_BASE.row, berries_per_truss=(4, 8)),
    ),
}


def get_scene(name: str) -> SceneConfig:
    try:
        return SCENES[name]
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; choose one of: {', '.join(SCENES)}") from None
