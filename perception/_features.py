"""SIFT features, exact 2-NN matching with Lowe's ratio test, RANSAC homographies.

The paper (section 4.3) matches with FLANN; the exact matcher here finds the neighbours FLANN
approximates, and unlike FLANN's randomised trees gives the same matches in any process.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

__all__ = ["HomographyFit", "Matches", "fit_homography", "sift_matches"]


@dataclass(frozen=True, eq=False)
class Matches:
    """Putative correspondences that passed the ratio test.

    Attributes:
        src: (N, 2) float32 (x, y) in the source image.
        dst: (N, 2) float32 (x, y) in the destination image.
        n_src_keypoints: Keypoints found in the source.
        n_dst_keypoints: Keypoints found in the destination.
    """

    src: npt.NDArray[np.float32]
    dst: npt.NDArray[np.float32]
    n_src_keypoints: int
    n_dst_keypoints: int

    def __len__(self) -> int:
        return len(self.src)


@dataclass(frozen=True, eq=False)
class HomographyFit:
    """A RANSAC homography between two images.

    Attributes:
        H: (3, 3) src -> dst, or None when too few inliers were found.
        n_matches: Ratio-test matches.
        n_inliers: RANSAC inliers.
    """

    H: npt.NDArray[np.float64] | None
    n_matches: int
    n_inliers: int


def sift_matches(
    src: npt.NDArray[np.uint8],
    dst: npt.NDArray[np.uint8],
    *,
    n_features: int = 1000,
    ratio: float = 0.75,
    src_mask: npt.NDArray[np.uint8] | None = None,
    dst_mask: npt.NDArray[np.uint8] | None = None,
    contrast_threshold: float = 0.04,
    max_shift: float | None = None,
) -> Matches:
    """SIFT keypoints in both images, exact 2-NN matching, Lowe's ratio test.

    Args:
        src: Grey uint8 source image.
        dst: Grey uint8 destination image.
        n_features: SIFT keypoints kept per image (the paper uses 1,000).
        ratio: Lowe's ratio: keep a match if its distance is below ``ratio`` times the
            second-best's.
        src_mask: uint8 mask of where to detect in ``src`` (non-zero = yes).
        dst_mask: The same for ``dst``.
        contrast_threshold: SIFT's contrast threshold (OpenCV's default 0.04; lower finds
            more keypoints on weak texture).
        max_shift: Guided matching: when the two images are already roughly aligned, a
            match must lie within this many px of its source position, and the ratio test
            compares only candidates within it (the matcher returns the 10 nearest descriptors).

    Returns:
        The matches (possibly none).
    """
    sift = cv2.SIFT_create(  # type: ignore[attr-defined]  # in cv2, missing from its stubs
        nfeatures=n_features, contrastThreshold=contrast_threshold
    )
    kp1, des1 = sift.detectAndCompute(src, src_mask)
    kp2, des2 = sift.detectAndCompute(dst, dst_mask)
    empty = np.zeros((0, 2), dtype=np.float32)
    if des1 is None or des2 is None or len(kp1) < 2 or len(kp2) < 2:
        return Matches(empty, empty, len(kp1), len(kp2))
    # Exact nearest neighbours, not FLANN's randomised k-d trees: those draw from the C
    # library's process-wide rand(), so the matches (and the registration, and every figure
    # after it) depended on what else the process had matched before; a long-running daemon
    # registered the same scan differently from one cycle to the next. A thousand SIFT
    # descriptors a side is a few milliseconds of brute force.
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    k = 2 if max_shift is None else min(10, len(kp2))
    pairs = matcher.knnMatch(des1.astype(np.float32), des2.astype(np.float32), k=k)
    if max_shift is not None:
        pairs = [
            [m for m in p if _distance(kp1[m.queryIdx].pt, kp2[m.trainIdx].pt) < max_shift]
            for p in pairs
        ]
    good = [p[0] for p in pairs if len(p) >= 2 and p[0].distance < ratio * p[1].distance]
    if max_shift is not None:
        # A lone candidate in the search window is unambiguous by construction.
        good += [p[0] for p in pairs if len(p) == 1]
    if not good:
        return Matches(empty, empty, len(kp1), len(kp2))
    a = np.array([kp1[m.queryIdx].pt for m in good], dtype=np.float32)
    b = np.array([kp2[m.trainIdx].pt for m in good], dtype=np.float32)
    return Matches(a, b, len(kp1), len(kp2))


def fiducial_matches(
    src: npt.NDArray[np.uint8],
    dst: npt.NDArray[np.uint8],
    *,
    dictionary: int = cv2.aruco.DICT_APRILTAG_36h11,
) -> Matches:
    """Corners of the fiducial markers (AprilTag by default) seen in both images, paired by id.

    OpenCV's ArUco detector with an AprilTag dictionary; each marker found in both images
    gives four exact correspondences, which no texture-poor scene (uniform leaves) lacks.
    A marker id seen more than once in either image is ambiguous and skipped.
    """
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(dictionary), cv2.aruco.DetectorParameters()
    )
    found: list[dict[int, npt.NDArray[np.float32]]] = []
    counts: list[int] = []
    for image in (src, dst):
        corners, ids, _ = detector.detectMarkers(image)
        flat = [] if ids is None else [int(i) for i in ids.ravel()]
        counts.append(len(flat))
        found.append(
            {
                i: np.asarray(c, np.float32).reshape(4, 2)
                for i, c in zip(flat, corners, strict=True)
                if flat.count(i) == 1
            }  # fmt: skip
        )
    shared = sorted(set(found[0]) & set(found[1]))
    if not shared:
        empty = np.zeros((0, 2), dtype=np.float32)
        return Matches(empty, empty, counts[0], counts[1])
    a = np.concatenate([found[0][i] for i in shared])
    b = np.concatenate([found[1][i] for i in shared])
    return Matches(a, b, counts[0], counts[1])


def _distance(a: tuple[float, float], b: tuple[float, float]) -> float:
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


def fit_homography(
    matches: Matches, *, threshold: float = 3.0, min_inliers: int = 12
) -> HomographyFit:
    """RANSAC homography (Eq. 3) from matches; ``H`` is None with fewer than ``min_inliers``.

    Args:
        matches: The correspondences.
        threshold: RANSAC reprojection threshold, destination px.
        min_inliers: The fewest inliers accepted.

    Returns:
        The fit.
    """
    if len(matches) < 4:
        return HomographyFit(None, len(matches), 0)
    H, inliers = cv2.findHomography(matches.src, matches.dst, cv2.RANSAC, threshold,
                                    maxIters=5000, confidence=0.999)  # fmt: skip
    n_inliers = int(inliers.sum()) if inliers is not None else 0
    if H is None or n_inliers < min_inliers:
        return HomographyFit(None, len(matches), n_inliers)
    return HomographyFit(np.asarray(H, dtype=np.float64), len(matches), n_inliers)
