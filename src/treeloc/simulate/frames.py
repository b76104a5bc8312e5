"""Frames: site (simulation) -> orchard (geo-referenced, UTM-like) -> survey (map or odometry).

* orchard = ``R(bearing) @ site_xy + offset_xy``, ``z + offset_z`` (shared by every survey of
  one orchard seed; the ``map`` and ``dense`` surveys are written in it).
* survey (odometry, with slow drift) =
``R(theta(t)) @ (orchard_xy - anchor) + shift + drift_rate * tau``,
  ``theta(t) = theta0 + omega * tau``, ``tau = t - t_ref``; ``z - anchor_z + dz_rate * tau``.
  The map survey uses the identity (theta0 = omega = 0, anchor = shift = 0).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray


def _rot(theta: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    return np.cos(theta), np.sin(theta)


@dataclass(frozen=True)
class SiteToOrchard:
    """Rigid site-frame -> orchard-frame map (the orchard's geo-reference)."""

    bearing_rad: float
    offset: tuple[float, float, float]

    def apply(self, xyz: NDArray[np.float64]) -> NDArray[np.float64]:
        c, s = np.cos(self.bearing_rad), np.sin(self.bearing_rad)
        out = np.empty_like(xyz, dtype=np.float64)
        out[:, 0] = c * xyz[:, 0] - s * xyz[:, 1] + self.offset[0]
        out[:, 1] = s * xyz[:, 0] + c * xyz[:, 1] + self.offset[1]
        out[:, 2] = xyz[:, 2] + self.offset[2]
        return out

    def invert(self, xyz: NDArray[np.float64]) -> NDArray[np.float64]:
        """Orchard frame (n,3) -> site frame."""
        c, s = np.cos(self.bearing_rad), np.sin(self.bearing_rad)
        px = xyz[:, 0] - self.offset[0]
        py = xyz[:, 1] - self.offset[1]
        out = np.empty_like(xyz, dtype=np.float64)
        out[:, 0] = c * px + s * py
        out[:, 1] = -s * px + c * py
        out[:, 2] = xyz[:, 2] - self.offset[2]
        return out


@dataclass(frozen=True)
class FrameTransform:
    """Orchard frame <-> a survey's frame, possibly drifting with time (see module docstring)."""

    theta0_rad: float = 0.0
    omega_rad_s: float = 0.0
    anchor: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shift: tuple[float, float] = (0.0, 0.0)
    drift_m_s: tuple[float, float] = (0.0, 0.0)
    dz_m_s: float = 0.0
    t_ref: float = 0.0

    @property
    def is_identity(self) -> bool:
        return self == FrameTransform()

    def theta(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.theta0_rad + self.omega_rad_s * (np.asarray(t, dtype=np.float64) - self.t_ref)

    def from_orchard(self, xyz: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n,2|3) orchard-frame coordinates at times ``t`` (n,) -> survey frame."""
        xyz = np.asarray(xyz, dtype=np.float64)
        if self.is_identity:
            return xyz.copy()
        t = np.broadcast_to(np.asarray(t, dtype=np.float64), xyz.shape[:1])
        tau = t - self.t_ref
        c, s = _rot(self.theta(t))
        px = xyz[:, 0] - self.anchor[0]
        py = xyz[:, 1] - self.anchor[1]
        out = np.empty_like(xyz)
        out[:, 0] = c * px - s * py + self.shift[0] + self.drift_m_s[0] * tau
        out[:, 1] = s * px + c * py + self.shift[1] + self.drift_m_s[1] * tau
        if xyz.shape[1] > 2:
            out[:, 2] = xyz[:, 2] - self.anchor[2] + self.dz_m_s * tau
        return out

    def to_orchard(self, xyz: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n,2|3) survey-frame coordinates at times ``t`` (n,) -> orchard frame (inverse)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        if self.is_identity:
            return xyz.copy()
        t = np.broadcast_to(np.asarray(t, dtype=np.float64), xyz.shape[:1])
        tau = t - self.t_ref
        c, s = _rot(self.theta(t))
        qx = xyz[:, 0] - self.shift[0] - self.drift_m_s[0] * tau
        qy = xyz[:, 1] - self.shift[1] - self.drift_m_s[1] * tau
        out = np.empty_like(xyz)
        out[:, 0] = c * qx + s * qy + self.anchor[0]
        out[:, 1] = -s * qx + c * qy + self.anchor[1]
        if xyz.shape[1] > 2:
            out[:, 2] = xyz[:, 2] + self.anchor[2] - self.dz_m_s * tau
        return out

    def to_json(self, site: SiteToOrchard | None = None) -> str:
        d = {
            "description": (
                "survey = R(theta0 + omega*(t - t_ref)) @ (orchard_xy - anchor_xy) + shift + "
                "drift*(t - t_ref); z_survey = z_orchard - anchor_z + dz*(t - t_ref). "
                "orchard = R(bearing) @ site_xy + offset."
            ),
            "survey_to_orchard": asdict(self),
            "identity": self.is_identity,
        }
        if site is not None:
            d["site_to_orchard"] = asdict(site)
        return json.dumps(d, indent=1)

    @staticmethod
    def from_json(text: str) -> FrameTransform:
        d = json.loads(text)["survey_to_orchard"]
        return FrameTransform(
            theta0_rad=d["theta0_rad"],
            omega_rad_s=d["omega_rad_s"],
            anchor=tuple(d["anchor"]),
            shift=tuple(d["shift"]),
            drift_m_s=tuple(d["drift_m_s"]),
            dz_m_s=d["dz_m_s"],
            t_ref=d["t_ref"],
        )
