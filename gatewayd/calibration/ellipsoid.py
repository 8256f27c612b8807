"""Runtime accelerometer calibration, 3-axis (ISM330DHCX): an ellipsoid through still poses.

The same model as the 2-axis case in three dimensions: r = A u + b with |u| = 1; a least-squares
quadric through still window means gives b and P = (A A^T)^-1, and M (M^T M = P) corrects bias, scale
and misalignment. ``triangular`` takes M upper-triangular (z, then y, define the frame), ``symmetric``
the smallest correction. Quality counts distinct still poses (``sector_deg`` apart) and how well they
span the sphere (the smallest eigenvalue of the mean outer product of their directions: 1/3 for an
even spread, 0 for poses on one great circle, where the fit cannot see the third axis).
"""

from __future__ import annotations

import math

import numpy as np

from gatewayd.calibration.runtime2d import FitResult, correction_from_shape

MIN_POSES = 6
OK_POSES = 9  # the quadric has 9 unknowns
GOOD_POSES = 14
OK_SPREAD = 0.08
GOOD_SPREAD = 0.15


def fit_ellipsoid(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and shape P of the least-squares quadric through (N, 3) points."""
    x, y, z = points.T
    design = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z])
    th, *_ = np.linalg.lstsq(design, np.ones_like(x), rcond=None)
    q = np.array([[th[0], th[3], th[4]], [th[3], th[1], th[5]], [th[4], th[5], th[2]]])
    if np.any(np.linalg.eigvalsh(q) <= 0):
        raise np.linalg.LinAlgError("the points do not lie on an ellipsoid")
    centre = -np.linalg.solve(q, th[6:9])
    k = 1.0 + centre @ q @ centre
    if k <= 0:
        raise np.linalg.LinAlgError("degenerate quadric")
    return centre, q / k


class Ellipsoid3D:
    """Collects still poses (one averaged point per pose) and fits them."""

    def __init__(self, *, sector_deg: float = 15.0, frame: str = "triangular", noise_g: float = 1e-4) -> None:
        self.sector_deg = sector_deg
        self.frame = frame
        self.noise_g = noise_g
        self._poses: list[list[np.ndarray]] = []  # per pose: its points
        self._dirs: list[np.ndarray] = []
        self.last: FitResult | None = None

    @property
    def points(self) -> int:
        return sum(len(p) for p in self._poses)

    @property
    def poses(self) -> int:
        return len(self._poses)

    def add(self, a: np.ndarray, temperature_c: float = math.nan) -> None:
        a = np.asarray(a, dtype=float)[:3]
        if not np.all(np.isfinite(a)) or np.linalg.norm(a) < 0.5:
            return
        d = a / np.linalg.norm(a)
        cos_lim = math.cos(math.radians(self.sector_deg))
        for i, di in enumerate(self._dirs):
            if float(d @ di) > cos_lim:
                self._poses[i].append(a)
                if len(self._poses[i]) > 16:
                    del self._poses[i][0]
                return
        self._poses.append([a])
        self._dirs.append(d)

    def spread(self) -> float:
        if not self._dirs:
            return 0.0
        d = np.asarray(self._dirs)
        return float(np.linalg.eigvalsh(d.T @ d / d.shape[0])[0])

    def fit(self) -> FitResult:
        n_pose = self.poses
        spread = self.spread()
        eye = np.eye(3)
        cov = n_pose * 1.0  # reported as "coverage": distinct poses
        if n_pose < MIN_POSES:
            self.last = FitResult(
                np.zeros(3),
                eye,
                "UNKNOWN",
                math.nan,
                self.points,
                cov,
                f"{n_pose} distinct poses: need {MIN_POSES}",
            )
            return self.last
        if spread < OK_SPREAD:  # all poses near one plane: the quadric is degenerate, do not even fit
            self.last = FitResult(
                np.zeros(3),
                eye,
                "POOR",
                math.nan,
                self.points,
                cov,
                f"{n_pose} poses, spread {spread:.2f}: poses near one plane leave an axis unseen; "
                f"need spread >= {OK_SPREAD} (tilt the device out of that plane)",
            )
            return self.last
        pts = np.asarray([a for p in self._poses for a in p])  # every point: a pose mean would cut corners
        try:
            centre, shape = fit_ellipsoid(pts)
            m = correction_from_shape(shape, self.frame)
        except np.linalg.LinAlgError as exc:
            self.last = FitResult(np.zeros(3), eye, "POOR", math.nan, self.points, cov, f"fit failed: {exc}")
            return self.last
        resid_mg = float(np.sqrt(np.mean((np.linalg.norm((pts - centre) @ m.T, axis=1) - 1.0) ** 2)) * 1e3)
        good_resid = 3.0 * self.noise_g * 1e3 + 0.3  # window-mean noise + nonlinearity allowance
        if (
            np.any(np.abs(centre) > 0.2)
            or np.any(np.abs(np.diag(m) - 1.0) > 0.2)
            or np.any(np.abs(m - np.diag(np.diag(m))) > 0.2)
        ):
            q, why = "POOR", "implausible result (offset > 200 mg or scale/misalignment > 20 %)"
        elif resid_mg > 5 * good_resid:
            q, why = "POOR", f"residual {resid_mg:.3f} mg: poses not still?"
        elif n_pose < OK_POSES or spread < OK_SPREAD:
            q, why = (
                "POOR",
                f"{n_pose} poses, spread {spread:.2f}: need {OK_POSES} poses spread >= {OK_SPREAD}",
            )
        elif n_pose >= GOOD_POSES and spread >= GOOD_SPREAD and resid_mg <= good_resid:
            q, why = "GOOD", ""
        else:
            q, why = (
                "OK",
                f"{n_pose} poses, spread {spread:.2f}: {GOOD_POSES} spread >= {GOOD_SPREAD} for GOOD",
            )
        self.last = FitResult(centre, m, q, resid_mg, self.points, cov, why)
        return self.last

    def clear(self) -> None:
        self._poses.clear()
        self._dirs.clear()
        self.last = None
