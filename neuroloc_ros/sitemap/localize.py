"""Refinement (localize stage): NeuroLoc's pose picks keyframes, their 3D points and PnP make it exact.

For one image and NeuroLoc's pose of it: the keyframes nearest that pose and those nearest in the
retrieval thumbnail give the candidate 3D points; the image's local features are matched to them
(ratio test), `cv2.solvePnPRansac` (USAC: P3P samples, MSAC scores) finds the inliers,
`cv2.solvePnPRefineLM` refines on them (twice, re-collecting the inliers in between). When that
fails (NeuroLoc lost: its keyframes show another part of the site), the keyframes nearest in
appearance alone are tried. The pose's covariance is the Gauss-Newton one of the reprojection
residuals, sigma^2 (J^T J)^-1 with J over the world-frame position and rotation (the convention of
the node's covariance: x y z in m^2, rotation about the map axes in rad^2), scaled by the map's
calibration.

Evidence decides, in the map's own scale (`scale.py`): a pose within the map's correction limits of
NeuroLoc's needs `min_inliers`; one further away needs overwhelming evidence (`strong_inliers`
inliers spread over at least STRONG_SPREAD of the image), since NeuroLoc's pose is a prior that
picks keyframes, not a leash. Anything short of a verified pose is a fallback with its reason,
never a half-refined pose: too few matches or inliers, a degenerate or non-finite solution, or a
pose far from NeuroLoc's on ordinary evidence.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from msg_adapters.camera import PinholeCamera, same_aspect, scaled_camera, undistort_points
from msg_adapters.pose import quat_to_matrix, rotation_error_deg
from neuroloc_ros.modelfile.site_map import SiteMap
from neuroloc_ros.sitemap.features import Extractor, LocalFeatures, extract_features, make_extractor
from neuroloc_ros.sitemap.geometry import camera_from_world, optical_axes, pose_from_rvec
from neuroloc_ros.sitemap.keyframes import nearest_keyframes
from neuroloc_ros.sitemap.matching import match_descriptors
from neuroloc_ros.sitemap.scale import LEGACY, MapScale
from neuroloc_ros.sitemap.thumbnails import thumbnail

__all__ = [
    "FALLBACKS",
    "REFINED",
    "SOURCES",
    "RefineOptions",
    "Refinement",
    "Refiner",
    "confidence_of",
    "image_spread",
    "map_scale",
]

log = logging.getLogger(__name__)

REFINED = "refined"
FALLBACKS = (
    "wrong_size",
    "no_keyframes",
    "few_matches",
    "few_inliers",
    "degenerate",
    "far_from_neuroloc",
    "wrong_camera",
)
"""Why a frame fell back: image not of the camera's aspect, no candidate keyframe, too few matches
or inliers, a degenerate or non-finite solution, a refined pose too far from NeuroLoc's on ordinary
evidence, inliers that put the focal length elsewhere than the camera's."""
RANSAC_CONFIDENCE = 0.9999
RANSAC_MAX_ITERATIONS = 1000
RANSAC_SEED = 0
SOURCES = ("neuroloc", "retrieval")
"""Which keyframes held most of a refined pose's inliers: those near NeuroLoc's pose, or in appearance."""
FOCAL_TOLERANCE = 0.15
"""The camera's focal length is trusted within 15 %: the pose's covariance carries that much focal
uncertainty (a prior on log f in the Gauss-Newton information), and a frame whose inliers put log f
further than this plus 3 sigma from the camera's falls back (`wrong_camera`): PnP with a wrong focal
length trades it for depth and still fits, confidently wrong (issue 26: a 1.3x zoom gave 0.5 m at
confidence 0.87). Chosen on the demo's training tail: at 5 % the inliers' one-step estimate flagged
10 of its 67 solved frames, at 15 % one."""
SPREAD_GRID = 8
STRONG_SPREAD = 0.2
"""Overwhelming evidence covers at least a fifth of an 8 x 8 grid over the image with inliers."""


@dataclass(frozen=True)
class RefineOptions:
    """The refinement's thresholds (node parameters `refine_*`; defaults not tuned on any test pass)."""

    candidates: int = 8
    retrieval_candidates: int = 4
    query_features: int = 1000
    """Features of the live image (at most the map's own per keyframe): on the training tail 1,000
    refine as 2,000 do (60 of 60 tail frames, median 1.65 against 1.61 cm, the same p95), and the
    matching of the demo bag's most textured frames takes 28 instead of 39 ms."""
    max_candidate_angle_deg: float = 60.0
    ratio: float = 0.85
    ransac_error_px: float = 6.0
    min_inliers: int = 30
    max_correction_m: float = 0.0
    """0: the map's own limit (3x NeuroLoc's p90 error on unseen frames, scale.py)."""
    max_correction_deg: float = 0.0
    """0: the map's own limit."""
    strong_inliers: int = 100
    """Inliers (spread over STRONG_SPREAD of the image) that accept a pose beyond the limits; 0: never."""


@dataclass(frozen=True)
class Refinement:
    """One frame's outcome: status `refined` with the verified pose, else one of FALLBACKS and the reason."""

    status: str
    reason: str
    position: NDArray[np.float64] | None = None
    orientation_wxyz: NDArray[np.float64] | None = None
    covariance_66: NDArray[np.float64] | None = None
    confidence: float = 0.0
    matches: int = 0
    inliers: int = 0
    reprojection_px: float = math.nan
    keyframes: tuple[int, ...] = ()
    source: str = ""
    """One of SOURCES for a refined pose."""
    spread: float = 0.0
    """The share of an 8 x 8 grid over the image that holds inliers."""
    beyond_prior: bool = False
    """Accepted on overwhelming evidence although beyond the correction limits from NeuroLoc's pose."""
    inlier_mask: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool), repr=False)
    """Which of the matches are inliers (refined poses)."""

    @property
    def refined(self) -> bool:
        """Whether the pose was verified and refined."""
        return self.status == REFINED


def confidence_of(covariance_66: NDArray[np.float64], half_sigma: float) -> float:
    """A refined pose's confidence in (0, 1): 1 / (1 + sigma / half_sigma), sigma its position RMS.

    `half_sigma` is the map's (MapScale.confidence_sigma): the confidence means the same in any scene.
    """
    sigma = math.sqrt(max(float(np.trace(covariance_66[:3, :3])) / 3.0, 0.0))
    return 1.0 / (1.0 + sigma / half_sigma)


def image_spread(uv_N2: NDArray[np.float64], width: int, height: int) -> float:
    """The share of the cells of an 8 x 8 grid over a width x height image that hold a point."""
    cells = np.floor(uv_N2 / np.array([width, height]) * SPREAD_GRID).astype(np.int64)
    cells = cells[np.all((cells >= 0) & (cells < SPREAD_GRID), axis=1)]
    return len(np.unique(cells[:, 0] * SPREAD_GRID + cells[:, 1])) / SPREAD_GRID**2


def map_scale(site_map: SiteMap) -> MapScale:
    """The scale a map measured; LEGACY (today's room-sized limits) with one line for maps without one."""
    if not site_map.scale:
        log.warning(
            "site map of %d keyframes records no scale (built by an older release): judged by the "
            "limits of a 5 m room; rebuild it with `neuroloc map build`",
            site_map.keyframes,
        )
        return LEGACY
    return MapScale.from_dict(site_map.scale)


def _world_jacobian(
    xyz_N3: NDArray[np.float64],
    position: NDArray[np.float64],
    wxyz: NDArray[np.float64],
    k: NDArray[np.float64],
) -> NDArray[np.float64]:
    """d(pixels)/d(world position, rotation about the map axes), (2N, 6), by central differences."""
    r_wc = quat_to_matrix(wxyz)
    columns = []
    for axis in range(6):
        step = np.zeros(3)
        step[axis % 3] = 1e-5
        signed = []
        for sign in (1.0, -1.0):
            if axis < 3:
                c, r = position + sign * step, r_wc
            else:
                c, r = position, cv2.Rodrigues(sign * step)[0] @ r_wc
            r_cw = r.T
            pixels, _ = cv2.projectPoints(xyz_N3, cv2.Rodrigues(r_cw)[0], -r_cw @ c, k, None)
            signed.append(pixels.reshape(-1))
        columns.append((signed[0] - signed[1]) / 2e-5)
    return np.stack(columns, axis=1)


def _ransac(o: RefineOptions) -> cv2.UsacParams:
    """OpenCV's USAC for PnP: P3P samples scored by MSAC, a fixed seed (the same frame, the same pose).

    Three points a sample instead of EPnP's five: at 45 % inliers ~100 samples reach 0.9999
    confidence where five-point samples need ~500. On the training tail (AMD EPYC, AVX2) the
    refinement's p90 fell from 38.6 to 24.2 ms (max 76.5 to 31.1 ms) with the same poses (60 of 60
    refined, median 1.6 cm, p95 4.9 cm either way). LM refines the pose afterwards.
    """
    params = cv2.UsacParams()
    params.threshold = o.ransac_error_px
    params.confidence = RANSAC_CONFIDENCE
    params.maxIterations = RANSAC_MAX_ITERATIONS
    params.sampler = cv2.SAMPLING_UNIFORM
    params.score = cv2.SCORE_METHOD_MSAC
    params.loMethod = cv2.LOCAL_OPTIM_NULL
    params.final_polisher = cv2.NONE_POLISHER
    params.randomGeneratorState = RANSAC_SEED
    return params


class Refiner:
    """Refines poses against one site map; thread-compatible (one call at a time per instance)."""

    def __init__(self, site_map: SiteMap, options: RefineOptions | None = None) -> None:
        self.map = site_map
        self.options = options or RefineOptions()
        self.scale = map_scale(site_map)
        self._extractors: dict[int, Extractor] = {}
        a = site_map.arrays
        self._positions = a["keyframe_position_K3"]
        self._axes = optical_axes(a["keyframe_orientation_K4"])
        self._thumbnails = a["keyframe_thumbnail_KT"]
        self._xyz = a["point_xyz_P3"].astype(np.float64)
        self._descriptors = a["point_descriptor_PD"]
        order = np.argsort(a["observation_keyframe_O"], kind="stable")
        self._points_of = np.split(
            a["observation_point_O"][order],
            np.searchsorted(a["observation_keyframe_O"][order], np.arange(1, site_map.keyframes)),
        )
        self._scale_position = float(site_map.calibration.get("position_scale", 1.0))
        self._scale_rotation = float(site_map.calibration.get("rotation_scale", 1.0))

    @property
    def extractor(self) -> Extractor:
        """The live image's extractor: the map's feature, `options.query_features` of them at most."""
        count = min(self.options.query_features, self.map.max_features)
        if count not in self._extractors:  # a plain dict: the worst race builds one twice
            self._extractors[count] = make_extractor(self.map.feature, count)
        return self._extractors[count]

    def features(self, rgb: NDArray[np.uint8]) -> LocalFeatures:
        """The image's local features (the expensive part; the node runs it beside the network)."""
        return extract_features(self.extractor, rgb)

    def candidates(
        self, thumb: NDArray[np.float32], position: NDArray[np.float64], wxyz: NDArray[np.float64]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Keyframes near NeuroLoc's pose, and all keyframes ordered by the image's thumbnail."""
        o = self.options
        axis = optical_axes(wxyz[None])[0]
        near = nearest_keyframes(
            self._positions,
            self._axes,
            position,
            axis,
            count=o.candidates,
            max_angle_deg=o.max_candidate_angle_deg,
            degrees_per_unit=self.scale.degrees_per_unit,
        )
        similar = np.argsort(-(self._thumbnails @ thumb), kind="stable")
        return near, similar.astype(np.int64)

    def retrieve(self, thumb: NDArray[np.float32]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The retrieval baseline over the map: the pose of the keyframe nearest the image's thumbnail."""
        nearest = int(np.argmax(self._thumbnails @ thumb))
        return self._positions[nearest], self.map.arrays["keyframe_orientation_K4"][nearest]

    def camera_for(self, rgb: NDArray[np.uint8], camera: PinholeCamera | None) -> PinholeCamera | None:
        """The camera of `rgb`: `camera` (default the map's), scaled to the image's resolution.

        An image of the camera's aspect at another resolution scales K; None for another aspect.
        """
        camera = camera or self.map.camera
        height, width = rgb.shape[:2]
        if (height, width) == (camera.height, camera.width):
            return camera
        if not same_aspect((width, height), (camera.width, camera.height)):
            return None
        return scaled_camera(camera, width, height)

    def refine(
        self,
        rgb: NDArray[np.uint8],
        position: NDArray[np.float64],
        wxyz: NDArray[np.float64],
        *,
        camera: PinholeCamera | None = None,
        features: LocalFeatures | None = None,
        thumb: NDArray[np.float32] | None = None,
    ) -> Refinement:
        """Refine NeuroLoc's pose (position, w-first quaternion) of `rgb`; never raises on bad geometry.

        `camera` is the live image's (default: the map's); an image of the same aspect at another
        resolution scales its K, one of another aspect falls back. `features` and `thumb` (its
        thumbnail) are computed here unless given.
        """
        o = self.options  # read once: one frame, one setting
        live = self.camera_for(rgb, camera)
        if live is None:
            expected = camera or self.map.camera
            return Refinement(
                "wrong_size",
                f"image {rgb.shape[1]}x{rgb.shape[0]} is not of the camera's aspect "
                f"({expected.width}x{expected.height})",
            )
        near, similar = self.candidates(thumbnail(rgb) if thumb is None else thumb, position, wxyz)
        retrieved = similar[: max(o.retrieval_candidates, 0)]
        pooled = np.asarray(list(dict.fromkeys([*near.tolist(), *retrieved.tolist()])), dtype=np.int64)
        if len(pooled) == 0:
            return Refinement("no_keyframes", "no keyframe looks the way NeuroLoc's pose does")
        features = features if features is not None else self.features(rgb)
        prior = (position, wxyz)
        first = self._attempt((pooled, near), features, live, prior, o)
        if first.refined or o.retrieval_candidates <= 0:
            return first
        # NeuroLoc may be lost: its keyframes show another part of the site. Appearance alone, twice as deep.
        alone = similar[: 2 * o.retrieval_candidates]
        if set(alone.tolist()) == set(pooled.tolist()):
            return first
        second = self._attempt((alone, np.zeros(0, np.int64)), features, live, prior, o)
        return second if second.refined else first

    def _attempt(
        self,
        candidates: tuple[NDArray[np.int64], NDArray[np.int64]],
        features: LocalFeatures,
        camera: PinholeCamera,
        prior: tuple[NDArray[np.float64], NDArray[np.float64]],
        o: RefineOptions,
    ) -> Refinement:
        """Match the image to the points of the candidate keyframes (all, NeuroLoc's) and verify the pose."""
        keyframes, near = candidates
        points = np.unique(np.concatenate([self._points_of[i] for i in keyframes]))
        kf = tuple(int(i) for i in keyframes)
        if len(points) < 2 or len(features) < 2:
            return Refinement(
                "few_matches", f"{len(features)} features, {len(points)} map points", keyframes=kf
            )
        try:
            qi, pi = match_descriptors(
                features.descriptors_ND, self._descriptors[points], self.extractor.norm, ratio=o.ratio
            )
        except cv2.error as exc:
            return Refinement(
                "degenerate", f"matching failed ({str(exc).strip().splitlines()[-1]})", keyframes=kf
            )
        matches = len(qi)
        if matches < o.min_inliers:
            return Refinement(
                "few_matches", f"{matches} matches < {o.min_inliers}", matches=matches, keyframes=kf
            )
        xyz = self._xyz[points[pi]]
        uv = undistort_points(features.keypoints_N2[qi].astype(np.float64), camera, self.map.distortion)
        result = self._solve(xyz, uv, camera, prior, o, matches=matches, kf=kf)
        if not result.refined:
            return result
        return replace(result, source=self._source(points[pi][result.inlier_mask], keyframes, near))

    def _source(
        self, inlier_points: NDArray[np.int64], keyframes: NDArray[np.int64], near: NDArray[np.int64]
    ) -> str:
        """The source of the candidate keyframe that observes the most inlier points."""
        a = self.map.arrays
        seen = np.isin(a["observation_point_O"], inlier_points)
        counts = np.bincount(a["observation_keyframe_O"][seen], minlength=self.map.keyframes)[keyframes]
        best = int(keyframes[int(np.argmax(counts))])
        return SOURCES[0] if best in set(near.tolist()) else SOURCES[1]

    def _limits(self, o: RefineOptions) -> tuple[float, float]:
        """The correction limits: the options' where set (> 0), else the map's."""
        return (
            o.max_correction_m if o.max_correction_m > 0 else self.scale.max_correction,
            o.max_correction_deg if o.max_correction_deg > 0 else self.scale.max_correction_deg,
        )

    def _solve(
        self,
        xyz: NDArray[np.float64],
        uv: NDArray[np.float64],
        camera: PinholeCamera,
        prior: tuple[NDArray[np.float64], NDArray[np.float64]],
        o: RefineOptions,
        *,
        matches: int,
        kf: tuple[int, ...],
    ) -> Refinement:
        prior_position, prior_wxyz = prior
        k = camera.matrix()

        def fallback(status: str, reason: str, inliers: int = 0) -> Refinement:
            return Refinement(status, reason, matches=matches, inliers=inliers, keyframes=kf)

        try:
            ok, _, rvec, tvec, inliers = cv2.solvePnPRansac(xyz, uv, k.copy(), None, params=_ransac(o))
        except cv2.error:
            return fallback("degenerate", "PnP failed on degenerate matches")
        if not ok or inliers is None or len(inliers) < o.min_inliers:
            return fallback(
                "few_inliers",
                f"{0 if inliers is None else len(inliers)} inliers < {o.min_inliers}",
                0 if inliers is None else len(inliers),
            )
        keep = inliers.reshape(-1)
        for _ in range(2):
            rvec, tvec = cv2.solvePnPRefineLM(xyz[keep], uv[keep], k, None, rvec, tvec)
            pixels, _ = cv2.projectPoints(xyz, rvec, tvec, k, None)
            errors = np.linalg.norm(pixels.reshape(-1, 2) - uv, axis=1)
            keep = np.flatnonzero(errors < o.ransac_error_px)
            if len(keep) < o.min_inliers:
                return fallback(
                    "few_inliers", f"{len(keep)} inliers < {o.min_inliers} after refinement", len(keep)
                )
        rvec, tvec = cv2.solvePnPRefineLM(xyz[keep], uv[keep], k, None, rvec, tvec)
        position, wxyz = pose_from_rvec(rvec, tvec)
        r_cw, t_cw = camera_from_world(position, wxyz)
        depth = (xyz[keep] @ r_cw.T + t_cw)[:, 2]
        if not (np.isfinite(position).all() and np.isfinite(wxyz).all()) or np.mean(depth > 0) < 0.99:
            return fallback("degenerate", "PnP gave a pose behind its points", len(keep))
        moved = float(np.linalg.norm(position - prior_position))
        turned = float(rotation_error_deg(prior_wxyz, wxyz))
        limit_m, limit_deg = self._limits(o)
        spread = image_spread(uv[keep], camera.width, camera.height)
        beyond = moved > limit_m or turned > limit_deg
        strong = 0 < o.strong_inliers <= len(keep) and spread >= STRONG_SPREAD
        if beyond and not strong:
            return fallback(
                "far_from_neuroloc",
                f"refined pose {moved:.3g} / {turned:.1f} deg from NeuroLoc's (limits {limit_m:.3g} / "
                f"{limit_deg:.0f} deg) on {len(keep)} inliers over {spread:.0%} of the image",
                len(keep),
            )
        projected = cv2.projectPoints(xyz[keep], rvec, tvec, k, None)[0].reshape(-1, 2)
        residual = (projected - uv[keep]).reshape(-1)
        solved = self._covariance(xyz[keep], position, wxyz, k, (projected, residual))
        if solved is None:
            return fallback("degenerate", "degenerate geometry (the PnP Jacobian is singular)", len(keep))
        covariance, log_focal, log_focal_sigma = solved
        if abs(log_focal) > FOCAL_TOLERANCE + 3.0 * log_focal_sigma:
            return fallback(
                "wrong_camera",
                f"the {len(keep)} inliers put the focal length at {math.exp(log_focal):.2f}x the camera's "
                f"(+-{log_focal_sigma:.0%}): check camera_info and the map's camera",
                len(keep),
            )
        rms = float(np.sqrt(np.mean(residual**2) * 2.0))
        mask = np.zeros(len(uv), dtype=bool)
        mask[keep] = True
        return Refinement(
            REFINED,
            "",
            position,
            wxyz,
            covariance,
            confidence_of(covariance, self.scale.confidence_sigma),
            matches,
            len(keep),
            rms,
            kf,
            spread=spread,
            beyond_prior=beyond,
            inlier_mask=mask,
        )

    def _covariance(
        self,
        xyz: NDArray[np.float64],
        position: NDArray[np.float64],
        wxyz: NDArray[np.float64],
        k: NDArray[np.float64],
        fit: tuple[NDArray[np.float64], NDArray[np.float64]],
    ) -> tuple[NDArray[np.float64], float, float] | None:
        """The pose's calibrated covariance with the focal length a nuisance, and the focal evidence.

        One Gauss-Newton step over (pose, log f) from the pose found: log f's step and its sigma
        say where the inliers put the focal length; the pose's covariance is the marginal of the
        7 x 7 one with the FOCAL_TOLERANCE prior on log f, plus the outer product of the pose's own
        step (what a focal length at the inliers' estimate would move the pose by).
        """
        projected, residual = fit  # the inliers' pixels at the pose found, and their residuals
        jacobian = _world_jacobian(xyz, position, wxyz, k)
        focal = (projected - k[:2, 2]).reshape(-1)
        full = np.c_[jacobian, focal]
        information = full.T @ full
        if not np.isfinite(information).all() or np.linalg.cond(information[:6, :6]) > 1e14:
            return None
        dof = max(len(residual) - 7, 1)
        sigma2 = max(float(residual @ residual) / dof, 0.05**2)
        try:
            free = np.linalg.inv(information)
            step = -(free @ (full.T @ residual))
            prior = information.copy()
            prior[6, 6] += sigma2 / FOCAL_TOLERANCE**2
            covariance = sigma2 * np.linalg.inv(prior)[:6, :6] + np.outer(step[:6], step[:6])
        except np.linalg.LinAlgError:
            return None
        log_focal = float(step[6])
        log_focal_sigma = math.sqrt(max(sigma2 * float(free[6, 6]), 0.0))
        scale = np.sqrt(np.r_[[self._scale_position] * 3, [self._scale_rotation] * 3])
        covariance = covariance * np.outer(scale, scale)
        covariance = 0.5 * (covariance + covariance.T)
        if not np.isfinite(covariance).all() or np.linalg.eigvalsh(covariance).min() <= 0.0:
            return None
        if not (math.isfinite(log_focal) and math.isfinite(log_focal_sigma)):
            return None
        return covariance, log_focal, log_focal_sigma
