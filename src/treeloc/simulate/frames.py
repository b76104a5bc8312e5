"""Frames: row -> site (simulation) -> orchard (geo-referenced, UTM-like) -> survey (map or
odometry).

* row frame ``(u, v)``: ``u`` along the lines, ``v`` across them; site = :class:`Bend` of it
  (the identity for straight lines).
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


@dataclass(frozen=True)
class Bend:
    """Row frame ``(u, v)`` -> site frame ``(x, y)`` for lines bent into concentric arcs.

    With ``R = 1 / curvature_per_m`` (signed; > 0 bends towards +v), the line at ``v`` is the
    arc of radius ``R - v`` about the centre ``(0, R)``, and ``u`` is the arc length along the
    line ``v = 0``: ``phi = u / R``, ``x = (R - v) sin(phi)``, ``y = R - (R - v) cos(phi)``. A
    line at ``v`` then has arc length ``u (1 - v / R)``: to keep the trees of every line at
    their spacing, place them at ``u = a / (1 - v / R)`` (:meth:`u_of_arc`). The scan plane of
    a vehicle at ``u`` (perpendicular to its heading: a radius) crosses every line at the same
    ``u``. ``curvature_per_m = 0`` is the identity (straight lines).
    """

    curvature_per_m: float = 0.0

    @property
    def is_straight(self) -> bool:
        return self.curvature_per_m == 0.0

    def heading(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n,) direction of +u in the site frame (radians from +x)."""
        return self.curvature_per_m * np.asarray(u, dtype=np.float64)

    def u_of_arc(self, arc_m: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
        """Row-frame ``u`` of the point at arc length ``arc_m`` along the line at ``v``."""
        return np.asarray(arc_m, dtype=np.float64) / (1.0 - self.curvature_per_m * np.asarray(v))

    def to_site(self, uv: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n,2+) row frame -> site frame (columns beyond the second, e.g. z, are kept)."""
        uv = np.asarray(uv, dtype=np.float64)
        out = uv.copy()
        if self.is_straight:
            return out
        k = self.curvature_per_m
        phi = k * uv[:, 0]
        v = uv[:, 1]
        out[:, 0] = (1.0 - k * v) * np.sin(phi) / k
        out[:, 1] = 2.0 * np.sin(0.5 * phi) ** 2 / k + v * np.cos(phi)
        return out

    def to_row(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n,2+) site frame -> row frame (inverse of :meth:`to_site`)."""
        xy = np.asarray(xy, dtype=np.float64)
        out = xy.copy()
        if self.is_straight:
            return out
        big_r = 1.0 / self.curvature_per_m
        sgn = np.sign(big_r)
        r = sgn * np.hypot(xy[:, 0], xy[:, 1] - big_r)
        phi = np.arctan2(xy[:, 0] / r, (big_r - xy[:, 1]) / r)
        out[:, 0] = phi * big_r
        out[:, 1] = big_r - r
        return out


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
