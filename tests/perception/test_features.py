from __future__ import annotations

import cv2
import numpy as np

from clutterscope.perception import build_mosaic, centre_out_order, fit_homography, sift_matches


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    image = np.full((h, w), 90, np.uint8)
    for _ in range(220):
        c = rng.uniform(0, (w, h))
        size = rng.uniform(6, 30, 2)
        box = cv2.boxPoints(((c[0], c[1]), (size[0], size[1]), rng.uniform(0, 180)))
        cv2.fillConvexPoly(image, box.astype(np.int32), int(rng.integers(0, 255)))
    return cv2.GaussianBlur(image, (0, 0), 1.0)


def test_homography_is_recovered_from_a_synthetic_warp() -> None:
    src = _texture(400, 500)
    H = np.array([[0.97, 0.05, 12.0], [-0.04, 1.02, -7.0], [2e-5, -1e-5, 1.0]])
    dst = cv2.warpPerspective(src, H, (520, 420))
    fit = fit_homography(sift_matches(src, dst, n_features=1000))
    assert fit.H is not None and fit.n_inliers > 50
    corners = np.array([[[50, 50]], [[450, 50]], [[450, 350]], [[50, 350]]], np.float32)
    got = cv2.perspectiveTransform(corners, fit.H)
    want = cv2.perspectiveTransform(corners, H)
    assert np.abs(got - want).max() < 0.5


def test_unrelated_images_give_no_homography() -> None:
    fit = fit_homography(sift_matches(_texture(200, 200, 1), _texture(200, 200, 2)))
    assert fit.H is None


def test_centre_out_order() -> None:
    assert centre_out_order(3) == [1, 0, 2]
    assert centre_out_order(5) == [2, 1, 3, 0, 4]
    assert centre_out_order(1) == [0]


def test_mosaic_joins_overlapping_strips_with_the_canvas_translation() -> None:
    scene = _texture(300, 700, 3)
    strips = [scene[:, 0:300], scene[:, 200:500], scene[:, 400:700]]
    mosaic = build_mosaic([np.ascontiguousarray(s) for s in strips])
    assert mosaic.order == [1, 0, 2]
    # The left strip extends the canvas to the left: every transform carries the shift.
    for k, offset in enumerate((0, 200, 400)):
        H = mosaic.transforms[k]
        assert H is not None
        p = cv2.perspectiveTransform(np.array([[[10.0, 10.0]]]), H)[0, 0]
        q = cv2.perspectiveTransform(np.array([[[10.0, 10.0]]]), mosaic.transforms[0])[0, 0]
        assert abs((p[0] - q[0]) - offset) < 0.5 and abs(p[1] - q[1]) < 0.5
    assert mosaic.canvas.shape[1] >= 695


def _tag_board(size: tuple[int, int], tags: dict[int, tuple[int, int]]) -> np.ndarray:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    board = np.full(size, 200, dtype=np.uint8)
    for tag, (x, y) in tags.items():
        marker = cv2.aruco.generateImageMarker(dictionary, tag, 60)
        board[y - 10 : y + 70, x - 10 : x + 70] = 255  # white quiet zone
        board[y : y + 60, x : x + 60] = marker
    return board


def test_fiducial_corners_pair_up_by_marker_id_across_a_shift():
    from clutterscope.perception import fiducial_matches

    board = _tag_board((300, 400), {3: (40, 40), 7: (250, 160)})
    shifted = np.asarray(cv2.warpAffine(board, np.float32([[1, 0, 6.5], [0, 1, -4.0]]),
                                        (400, 300), borderValue=200))  # fmt: skip
    matches = fiducial_matches(board, shifted)
    assert len(matches) == 8  # four corners of each of the two markers
    np.testing.assert_allclose(matches.dst - matches.src, [[6.5, -4.0]] * 8, atol=0.5)


def test_no_fiducials_give_no_matches():
    from clutterscope.perception import fiducial_matches

    plain = np.full((100, 100), 128, dtype=np.uint8)
    assert len(fiducial_matches(plain, plain)) == 0


def test_matches_do_not_depend_on_the_process_wide_random_state() -> None:
    # FLANN's randomised k-d trees draw from the C library's rand(): a daemon that had
    # matched other scenes before (or anything else that called rand()) matched this pair
    # differently. The matches must be a function of the two images alone.
    import ctypes

    libc = ctypes.CDLL(None)
    src = _texture(240, 320, seed=3)
    dst = np.roll(src, (7, -11), axis=(0, 1))
    runs = []
    for state in (1, 12345, 987654321):
        libc.srand(state)
        m = sift_matches(src, dst, n_features=1000)
        runs.append((m.src.tobytes(), m.dst.tobytes()))
    assert len(runs[0][0]) > 0
    assert runs[0] == runs[1] == runs[2]
