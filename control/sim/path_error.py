"""The robot's own path error: smooth, seeded functions of arc length along the path.

Height error e(s) along the actuator axis (positive = the robot holds the actuator too far
from the part, so the pad presses less): a sum of ``path_error_components`` sinusoids with
wavelengths drawn log-uniformly in [min, max] wavelength, random phases and amplitudes
scaled so that Σ|A_k| equals ``path_error_amplitude_m`` - |e| never exceeds it and a typical
peak is a bit below. Such an error (robot calibration, joint compliance, CAD-to-part
mismatch) changes the pad compression at up to ~2 mm/s at 20 mm/s feed, which is exactly
what the force loop has to reject. The same construction gives small roll/pitch errors.
The error repeats on every cycle over the same path; the robot adds a smaller share that
does not (``SimRobot``, ``path_repeat_error_amplitude_m``, the same ``SmoothError``).
"""

from __future__ import annotations

import numpy as np

from control.sim.params import SimParams


class SmoothError:
    """Σ A_k·sin(2π·s/λ_k + φ_k), bounded by ``amplitude`` (units of ``amplitude``)."""

    def __init__(self, rng: np.random.Generator, amplitude: float, n: int,
                 min_wavelength_mm: float, max_wavelength_mm: float) -> None:
        self.wavelengths_mm = np.exp(rng.uniform(np.log(min_wavelength_mm),
                                                 np.log(max_wavelength_mm), n))
        self.phases = rng.uniform(0.0, 2.0 * np.pi, n)
        w = rng.uniform(0.3, 1.0, n)
        self.amplitudes = amplitude * w / np.sum(w)
        self.bound = float(amplitude)

    def __call__(self, s_mm: np.ndarray | float) -> np.ndarray:
        s = np.asarray(s_mm, dtype=float)[..., None]
        return np.sum(self.amplitudes * np.sin(2.0 * np.pi * s / self.wavelengths_mm
                                               + self.phases), axis=-1)


class PathError:
    """Height error [mm] and roll/pitch errors [rad] of the robot along a path."""

    def __init__(self, params: SimParams, rng: np.random.Generator) -> None:
        lo = params.path_error_min_wavelength_m * 1000.0
        hi = params.path_error_max_wavelength_m * 1000.0
        n = params.path_error_components
        self.height = SmoothError(rng, params.path_error_amplitude_m * 1000.0, n, lo, hi)
        self.roll = SmoothError(rng, params.pose_error_amplitude_rad, n, lo, hi)
        self.pitch = SmoothError(rng, params.pose_error_amplitude_rad, n, lo, hi)

    def height_mm(self, s_mm: np.ndarray | float) -> np.ndarray:
        return self.height(s_mm)
