"""The paper's kinematic model, equation (1), and wheel speeds, equation (5).

x' = (V_R + V_L)/2 cos(alpha), y' = (V_R + V_L)/2 sin(alpha), alpha' = (V_R - V_L)/L.
Units: mm, mm/s, rad, rad/s, seconds. Pure functions, no I/O.
"""

from __future__ import annotations

import math


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def unicycle_to_wheels(v: float, w: float, wheel_distance_mm: float) -> tuple[float, float]:
    """Equation (5): (V_L, V_R) in mm/s from v (mm/s) and w (rad/s)."""
    half = 0.5 * wheel_distance_mm * w
    return v - half, v + half


def wheels_to_unicycle(vl: float, vr: float, wheel_distance_mm: float) -> tuple[float, float]:
    """Inverse of equation (5): (v mm/s, w rad/s) from wheel speeds in mm/s."""
    return 0.5 * (vr + vl), (vr - vl) / wheel_distance_mm


def saturate_wheels(vl: float, vr: float, limit_mm_s: float) -> tuple[float, float, bool]:
    """Scale both wheel speeds by one factor so that neither exceeds ``limit_mm_s``.

    Keeping the ratio keeps the curvature. Returns (vl, vr, saturated).
    """
    m = max(abs(vl), abs(vr))
    if m <= limit_mm_s or m == 0.0:
        return vl, vr, False
    k = limit_mm_s / m
    return vl * k, vr * k, True


def integrate_pose(
    x: float, y: float, theta: float, vl: float, vr: float, wheel_distance_mm: float, dt: float
) -> tuple[float, float, float]:
    """Advance equation (1) by ``dt`` seconds with constant wheel speeds (exact arc solution)."""
    v, w = wheels_to_unicycle(vl, vr, wheel_distance_mm)
    if abs(w) < 1e-9:
        return x + v * dt * math.cos(theta), y + v * dt * math.sin(theta), theta
    th2 = theta + w * dt
    r = v / w
    return x + r * (math.sin(th2) - math.sin(theta)), y - r * (math.cos(th2) - math.cos(theta)), wrap_angle(th2)
