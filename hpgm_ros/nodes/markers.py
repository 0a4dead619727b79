"""rviz markers of a posterior mixture: one covariance ellipsoid per component.

The maths (eigen-decomposition of each 3x3 position covariance, a proper rotation, its
quaternion) is plain numpy; :func:`ellipsoid_markers` builds the visualization_msgs carrier.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["quaternion", "ellipsoid_axes", "ellipsoid_markers"]


def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a proper rotation matrix (3, 3) (Shepperd's method)."""
    t = np.trace(R)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        return ((R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s)
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
    q = [0.0, 0.0, 0.0, 0.0]
    q[i] = 0.25 * s
    q[j] = (R[j, i] + R[i, j]) / s
    q[k] = (R[k, i] + R[i, k]) / s
    q[3] = (R[k, j] - R[j, k]) / s
    return tuple(q)


def ellipsoid_axes(cov_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(eigenvalues (3,), proper rotation (3, 3) whose columns are the axes) of a 3x3 covariance."""
    P = 0.5 * (cov_pos + cov_pos.T)
    lam, V = np.linalg.eigh(P)
    if np.linalg.det(V) < 0:
        V[:, 2] = -V[:, 2]
    return lam, V


def ellipsoid_markers(mixture, stamp_msg, frame_id: str, km_per_unit: float, n_sigma: float, namespace: str = "hpgm"):
    """MarkerArray: DELETEALL, then one SPHERE per component (position covariance ellipsoid).

    Position = component mean / ``km_per_unit``; axes along the eigenvectors of the 3x3
    position covariance; full axis lengths (Marker.scale) = 2 * n_sigma * sqrt(eigenvalue) /
    ``km_per_unit``; alpha grows with the component weight.
    """
    from visualization_msgs.msg import Marker, MarkerArray

    out = [Marker(action=Marker.DELETEALL, ns=namespace)]
    out[0].header.frame_id = frame_id
    out[0].header.stamp = stamp_msg
    wmax = float(np.max(mixture.weights))
    for k in range(mixture.n_components):
        lam, V = ellipsoid_axes(mixture.covs[k, :3, :3])
        m = Marker(ns=namespace, id=k, type=Marker.SPHERE, action=Marker.ADD)
        m.header.frame_id = frame_id
        m.header.stamp = stamp_msg
        pos = mixture.means[k, :3] / km_per_unit
        m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, pos)
        qx, qy, qz, qw = quaternion(V)
        m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = qx, qy, qz, qw
        size = 2.0 * n_sigma * np.sqrt(np.clip(lam, 0.0, None)) / km_per_unit
        m.scale.x, m.scale.y, m.scale.z = (float(max(s, 1e-9)) for s in size)
        w = float(mixture.weights[k]) / wmax
        m.color.r, m.color.g, m.color.b, m.color.a = 0.1, 0.6 + 0.4 * w, 1.0 - 0.6 * w, float(0.15 + 0.65 * w)
        out.append(m)
    return MarkerArray(markers=out)
