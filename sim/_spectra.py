"""Spectral building blocks: camera bands, the QTH lamp, colour science and spectral distances.

Everything here is a pure function of wavelength arrays (nm). Reflectances are fractions
(0-1) sampled on :data:`CAMERA_WAVELENGTHS` unless a function says otherwise.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from skimage.color import deltaE_ciede2000

FloatArray = npt.NDArray[np.float64]

#: Band spacing of the simulated VNIR pushbroom camera, nm. It is the spacing that puts band
#: centres on the three wavelengths the paper's section 4.2 quotes (477.27, 537.04, 707.48 nm are
#: bands 35, 62 and 139), i.e. a Headwall-like 2.2 nm grid.
_BAND_STEP_NM = (707.48 - 477.27) / 104.0
_BAND_START_NM = 477.27 - 35 * _BAND_STEP_NM

#: The pushbroom camera's 273 band centres, nm (399.8-1002.1 nm, 2.21 nm apart).
CAMERA_WAVELENGTHS: FloatArray = _BAND_START_NM + _BAND_STEP_NM * np.arange(273, dtype=np.float64)
CAMERA_WAVELENGTHS.setflags(write=False)

#: Band indices closest to the paper's red, green and blue bands (707.48, 537.04, 477.27 nm).
RGB_BAND_INDICES: tuple[int, int, int] = (139, 62, 35)

#: Nominal QTH filament colour temperature, K, once warm.
LAMP_NOMINAL_TEMPERATURE = 3000.0
#: Filament colour temperature right after switch-on, K (the filament is cool and the
#: halogen cycle has not settled yet).
LAMP_COLD_TEMPERATURE = 2600.0
#: Relative radiant output right after switch-on (1.0 once warm).
LAMP_COLD_OUTPUT = 0.55
#: First-order warm-up time constant, s. Lab practice waits 15-30 min for a QTH lamp; with
#: tau = 300 s the spectral output is within 0.5 % after ~25 min.
LAMP_WARMUP_TIME_CONSTANT = 300.0

_H = 6.62607015e-34  # Planck constant, J s
_C = 2.99792458e8  # speed of light, m/s
_KB = 1.380649e-23  # Boltzmann constant, J/K


def planck(wavelength_nm: npt.ArrayLike, temperature: float) -> FloatArray:
    """Blackbody spectral radiance (Planck's law).

    Args:
        wavelength_nm: wavelengths, nm.
        temperature: temperature, K.

    Returns:
        Spectral radiance, W sr^-1 m^-3, same shape as ``wavelength_nm``.
    """
    lam = np.asarray(wavelength_nm, dtype=np.float64) * 1e-9
    return np.asarray(
        2.0 * _H * _C**2 / lam**5 / np.expm1(_H * _C / (lam * _KB * temperature)),
        dtype=np.float64,
    )


def warm_fraction_after(seconds_on: float, tau: float = LAMP_WARMUP_TIME_CONSTANT) -> float:
    """Warm-up fraction of a lamp switched on ``seconds_on`` ago (first-order response).

    Args:
        seconds_on: time since switch-on, s (0 or negative means just switched on).
        tau: warm-up time constant, s.

    Returns:
        A value in [0, 1): 0 cold, approaching 1 once warm.
    """
    return float(1.0 - np.exp(-max(seconds_on, 0.0) / tau))


def lamp_spectrum(
    warm_fraction: float = 1.0,
    wavelengths: npt.ArrayLike = CAMERA_WAVELENGTHS,
) -> FloatArray:
    """Relative spectral irradiance of the QTH work lights.

    A tungsten-halogen filament is close to a greybody, so the spectrum is Planck's law at a
    colour temperature that rises from :data:`LAMP_COLD_TEMPERATURE` to
    :data:`LAMP_NOMINAL_TEMPERATURE` while the total output rises from
    :data:`LAMP_COLD_OUTPUT` to 1, both linearly in ``warm_fraction`` (which itself follows a
    first-order time response, see :func:`warm_fraction_after`).

    Args:
        warm_fraction: 0 just switched on, 1 fully warm. Clipped to [0, 1].
        wavelengths: wavelengths, nm.

    Returns:
        Irradiance, normalised so that the warm lamp has mean 1 over 400-1000 nm.
    """
    f = float(np.clip(warm_fraction, 0.0, 1.0))
    temperature = LAMP_COLD_TEMPERATURE + f * (LAMP_NOMINAL_TEMPERATURE - LAMP_COLD_TEMPERATURE)
    output = LAMP_COLD_OUTPUT + f * (1.0 - LAMP_COLD_OUTPUT)
    grid = np.linspace(400.0, 1000.0, 601)
    norm = planck(grid, LAMP_NOMINAL_TEMPERATURE).mean()
    spectrum: npt.NDArray[np.float64] = output * planck(wavelengths, temperature) / norm
    return spectrum


def camera_throughput(wavelengths: npt.ArrayLike = CAMERA_WAVELENGTHS) -> FloatArray:
    """Relative quantum efficiency x optics throughput of the pushbroom camera per band.

    A front-illuminated silicon CMOS VNIR sensor behind a grating: QE peaks near 600 nm,
    falls in the blue (poly-Si gate absorption) and in the NIR (silicon absorption depth
    exceeds the pixel depth). Modelled as a smooth product of two logistic edges, peak 1.

    Args:
        wavelengths: wavelengths, nm.

    Returns:
        Throughput in (0, 1].
    """
    lam = np.asarray(wavelengths, dtype=np.float64)
    blue = 1.0 / (1.0 + np.exp(-(lam - 430.0) / 25.0))
    nir = 1.0 / (1.0 + np.exp((lam - 870.0) / 70.0))
    t = blue * nir
    return np.asarray(t / t.max(), dtype=np.float64)


def _gauss_piecewise(x: FloatArray, mu: float, s_lo: float, s_hi: float) -> FloatArray:
    s = np.where(x < mu, s_lo, s_hi)
    return np.asarray(np.exp(-0.5 * ((x - mu) / s) ** 2), dtype=np.float64)


def cie1931_cmf(wavelength_nm: npt.ArrayLike) -> FloatArray:
    """CIE 1931 2-degree colour matching functions, analytic multi-lobe fit.

    Uses the piecewise-Gaussian fit of Wyman, Sloan and Shirley (2013), "Simple analytic
    approximations to the CIE XYZ color matching functions", JCGT 2(2), which matches the
    tabulated functions to well under the precision needed for delta-E of a few units and
    needs no data file.

    Args:
        wavelength_nm: wavelengths, nm.

    Returns:
        Array (..., 3) of x-bar, y-bar, z-bar.
    """
    x = np.asarray(wavelength_nm, dtype=np.float64)
    xb = (
        1.056 * _gauss_piecewise(x, 599.8, 37.9, 31.0)
        + 0.362 * _gauss_piecewise(x, 442.0, 16.0, 26.7)
        - 0.065 * _gauss_piecewise(x, 501.1, 20.4, 26.2)
    )
    yb = 0.821 * _gauss_piecewise(x, 568.8, 46.9, 40.5) + 0.286 * _gauss_piecewise(
        x, 530.9, 16.3, 31.1
    )
    zb = 1.217 * _gauss_piecewise(x, 437.0, 11.8, 36.0) + 0.681 * _gauss_piecewise(
        x, 459.0, 26.0, 13.8
    )
    return np.stack([xb, yb, zb], axis=-1)


# Linear sRGB from XYZ (IEC 61966-2-1, D65 white).
_XYZ_TO_SRGB = np.array(
    [
        [3.2404542, -1.5371385, -0.4985314],
        [-0.9692660, 1.8760108, 0.0415560],
        [0.0556434, -0.2040259, 1.0572252],
    ]
)
_D65_XYZ = np.array([0.95047, 1.0, 1.08883])
# Bradford cone response matrix, for white-balancing the lamp's white onto D65.
_BRADFORD = np.array(
    [[0.8951, 0.2664, -0.1614], [-0.7502, 1.7135, 0.0367], [0.0389, -0.0685, 1.0296]]
)


def reflectance_to_xyz(
    reflectance: npt.ArrayLike,
    illuminant: npt.ArrayLike,
    wavelengths: npt.ArrayLike = CAMERA_WAVELENGTHS,
) -> tuple[FloatArray, FloatArray]:
    """Tristimulus values of surfaces under an illuminant, and of the illuminant's white.

    Args:
        reflectance: (..., B) reflectance on ``wavelengths``.
        illuminant: (B,) spectral irradiance on ``wavelengths``.
        wavelengths: (B,) nm. Only the visible part (< 780 nm) contributes.

    Returns:
        ``(xyz, white_xyz)``: (..., 3) and (3,), scaled so that the perfect white has Y = 1.
    """
    lam = np.asarray(wavelengths, dtype=np.float64)
    w = cie1931_cmf(lam) * np.asarray(illuminant, dtype=np.float64)[:, None]
    white = w.sum(axis=0)
    xyz = np.asarray(reflectance, dtype=np.float64) @ w / white[1]
    return xyz, white / white[1]


def xyz_to_lab(xyz: npt.ArrayLike, white_xyz: npt.ArrayLike) -> FloatArray:
    """CIE 1976 L*a*b* from XYZ relative to a reference white.

    Args:
        xyz: (..., 3) tristimulus values.
        white_xyz: (3,) reference white.

    Returns:
        (..., 3) L*, a*, b*.
    """
    t = np.asarray(xyz, dtype=np.float64) / np.asarray(white_xyz, dtype=np.float64)
    delta = 6.0 / 29.0
    f = np.where(t > delta**3, np.cbrt(t), t / (3 * delta**2) + 4.0 / 29.0)
    lab = np.stack(
        [
            116.0 * f[..., 1] - 16.0,
            500.0 * (f[..., 0] - f[..., 1]),
            200.0 * (f[..., 1] - f[..., 2]),
        ],
        axis=-1,
    )
    return np.asarray(lab, dtype=np.float64)


def reflectance_to_lab(
    reflectance: npt.ArrayLike,
    illuminant: npt.ArrayLike,
    wavelengths: npt.ArrayLike = CAMERA_WAVELENGTHS,
) -> FloatArray:
    """CIELAB colour of surfaces as seen under ``illuminant`` by an adapted observer.

    The reference white is the perfect diffuser under the same illuminant, which is what a
    white-balanced camera or an adapted eye uses.

    Args:
        reflectance: (..., B) reflectance.
        illuminant: (B,) irradiance.
        wavelengths: (B,) nm.

    Returns:
        (..., 3) L*a*b*.
    """
    xyz, white = reflectance_to_xyz(reflectance, illuminant, wavelengths)
    return xyz_to_lab(xyz, white)


def delta_e(
    reflectance_a: npt.ArrayLike,
    reflectance_b: npt.ArrayLike,
    illuminant: npt.ArrayLike | None = None,
    wavelengths: npt.ArrayLike = CAMERA_WAVELENGTHS,
) -> FloatArray:
    """CIEDE2000 colour difference between two surfaces under one illuminant.

    Args:
        reflectance_a: (..., B) reflectance.
        reflectance_b: (..., B) reflectance, broadcastable against ``reflectance_a``.
        illuminant: (B,) irradiance; the warm QTH lamp when None.
        wavelengths: (B,) nm.

    Returns:
        delta E 2000, shape of the broadcast leading dimensions (a 0-d array for two spectra).
    """
    ill = lamp_spectrum(1.0, wavelengths) if illuminant is None else illuminant
    lab_a = reflectance_to_lab(reflectance_a, ill, wavelengths)
    lab_b = reflectance_to_lab(reflectance_b, ill, wavelengths)
    return np.asarray(deltaE_ciede2000(lab_a, lab_b), dtype=np.float64)  # type: ignore[no-untyped-call]


def linear_rgb_from_reflectance(
    reflectance: npt.ArrayLike,
    illuminant: npt.ArrayLike | None = None,
    wavelengths: npt.ArrayLike = CAMERA_WAVELENGTHS,
) -> FloatArray:
    """White-balanced linear sRGB of surfaces (before clipping and gamma).

    The ToF camera's RGB sensor is modelled as the CIE 1931 observer (a sensor satisfying the
    Luther condition); its auto white balance maps the illuminant's white onto D65 with a
    Bradford transform.

    Args:
        reflectance: (..., B) reflectance.
        illuminant: (B,) irradiance; the warm QTH lamp when None.
        wavelengths: (B,) nm.

    Returns:
        (..., 3) linear RGB; the perfect white is (1, 1, 1).
    """
    ill = lamp_spectrum(1.0, wavelengths) if illuminant is None else illuminant
    xyz, white = reflectance_to_xyz(reflectance, ill, wavelengths)
    src = _BRADFORD @ white
    dst = _BRADFORD @ _D65_XYZ
    adapt = np.linalg.inv(_BRADFORD) @ np.diag(dst / src) @ _BRADFORD
    return np.asarray(xyz @ (_XYZ_TO_SRGB @ adapt).T, dtype=np.float64)


def rgb_from_reflectance(
    reflectance: npt.ArrayLike,
    illuminant: npt.ArrayLike | None = None,
    wavelengths: npt.ArrayLike = CAMERA_WAVELENGTHS,
    *,
    shading: npt.ArrayLike | float = 1.0,
) -> FloatArray:
    """White-balanced, gamma-encoded sRGB of surfaces as the ToF camera's RGB sensor sees them.

    See :func:`linear_rgb_from_reflectance` for the sensor model.

    Args:
        reflectance: (..., B) reflectance.
        illuminant: (B,) irradiance; the warm QTH lamp when None.
        wavelengths: (B,) nm.
        shading: scalar or (...) factor on the linear signal (Lambertian cosine, falloff).

    Returns:
        (..., 3) sRGB in [0, 1].
    """
    lin = linear_rgb_from_reflectance(reflectance, illuminant, wavelengths)
    lin = np.clip(lin * np.asarray(shading, dtype=np.float64)[..., None], 0.0, 1.0)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1.0 / 2.4) - 0.055)
    return np.asarray(srgb, dtype=np.float64)


def spectral_angle(
    a: npt.ArrayLike,
    b: npt.ArrayLike,
    wavelengths: npt.ArrayLike = CAMERA_WAVELENGTHS,
    band: tuple[float, float] | None = None,
) -> FloatArray:
    """Spectral angle (SAM) between spectra, rad, optionally restricted to a wavelength band.

    Args:
        a: (..., B) spectra.
        b: (..., B) spectra, broadcastable against ``a``.
        wavelengths: (B,) nm.
        band: ``(low_nm, high_nm)`` to compare only that range (e.g. (700, 1000) for NIR).

    Returns:
        Angle in [0, pi/2] for non-negative spectra.
    """
    a_ = np.asarray(a, dtype=np.float64)
    b_ = np.asarray(b, dtype=np.float64)
    if band is not None:
        lam = np.asarray(wavelengths, dtype=np.float64)
        sel = (lam >= band[0]) & (lam <= band[1])
        a_ = a_[..., sel]
        b_ = b_[..., sel]
    cos = (a_ * b_).sum(-1) / (np.linalg.norm(a_, axis=-1) * np.linalg.norm(b_, axis=-1))
    return np.asarray(np.arccos(np.clip(cos, -1.0, 1.0)), dtype=np.float64)


def resample(
    source_wavelengths: npt.ArrayLike,
    values: npt.ArrayLike,
    target_wavelengths: npt.ArrayLike = CAMERA_WAVELENGTHS,
    fwhm: float | None = None,
) -> FloatArray:
    """Resample a spectrum onto new band centres.

    With ``fwhm`` the source is first convolved with a Gaussian band response of that width
    (the spectrometer's slit function) evaluated on the source grid; otherwise it is linearly
    interpolated, which is adequate when the source is at least as fine as the target.

    Args:
        source_wavelengths: (S,) nm, increasing.
        values: (..., S) spectrum.
        target_wavelengths: (B,) nm.
        fwhm: band full width at half maximum, nm, or None.

    Returns:
        (..., B) resampled spectrum.
    """
    src = np.asarray(source_wavelengths, dtype=np.float64)
    val = np.asarray(values, dtype=np.float64)
    tgt = np.asarray(target_wavelengths, dtype=np.float64)
    if fwhm is None:
        return np.asarray(
            np.apply_along_axis(lambda v: np.interp(tgt, src, v), -1, val), dtype=np.float64
        )
    sigma = fwhm / 2.3548
    w = np.exp(-0.5 * ((tgt[:, None] - src[None, :]) / sigma) ** 2)
    w /= w.sum(axis=1, keepdims=True)
    return np.asarray(val @ w.T, dtype=np.float64)
