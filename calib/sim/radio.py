"""The DW1000 two-way-ranging radio model of the simulator, and its frozen default profile.

One measurement between the tag and an anchor, given the geometry (true range, the direction of the other end in
each antenna's frame, heights above the floor), what blocks the path (first-path loss and geometric excess delay
from :mod:`calib.sim.geometry`) and the environment's smooth random fields (:mod:`calib.sim.fields`):

- powers, dBm: direct path ``P = P1m - 10 n log10(d) + shadowing - pattern loss - obstacle loss``; the total
  (RSS) adds the multipath energy ``M`` and loses only part of the pattern and obstacle loss, because multipath
  arrives from other directions and around obstacles. So PM = RSS - FPPL = M + (1 - rho_pat) L_pat +
  (1 - rho_nlos) A_fp rises when the first path is blocked. The chip under-reports levels above -88 dBm
  (the inverse of arduino-dw1000's correction), and its estimates carry white noise.
- range: true range + antenna-delay offset + range bias versus received level (DecaWave APS011 table) + antenna
  pattern bias (group delay, proportional to the pattern loss) + ground-reflection merge bias at long range +
  a smooth multipath bias + NLoS excess (geometric slab or detour delay, and late detection of a weakened first
  path) + white noise growing at low first-path power; rare gross outliers; quantised to the DW1000 time unit.
- dropouts grow as the first path nears the receiver's sensitivity.
- registers: RXPACC from the first-path level (as in IIoT19), then CIR_PWR and FP_AMPL1..3 from the reported
  powers through :mod:`calib.records.dw1000`; the reported powers are recomputed from the integer registers, so a register
  line and a power line always agree.

PROFILE.md beside this file lists every parameter and how the default was fitted to Fontaine IIoT19.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from numpy.typing import NDArray

from calib.records import dw1000

log = logging.getLogger(__name__)

SPEED_OF_LIGHT_MPS = 299_792_458.0
# DW1000 time unit: 1 / (128 * 499.2 MHz) = 15.65 ps; the IIoT19 ranges step by multiples of c times this (4.7 mm).
DW1000_TICK_S = 1.0 / (128 * 499.2e6)

# DecaWave APS011 (Sources of error in DW1000 based TWR), range bias in cm versus received level, PRF 64 MHz,
# 500 MHz channels (1, 2, 3, 5): first entry at -93 dBm, one every 2 dBm up to -61 dBm. Reported minus true:
# weak signals read long, strong ones short (IIoT19 agrees: LoS bias -0.11 m below 3 m, +0.09 m beyond 20 m).
APS011_PRF64_500MHZ_CM: tuple[float, ...] = (
    8.1, 7.6, 7.1, 6.2, 4.9, 4.2, 3.5, 2.1, 0.0, -2.7, -5.1, -6.9, -8.2, -9.3, -10.0, -10.5, -11.0,
)
APS011_PRF16_500MHZ_CM: tuple[float, ...] = (
    11.0, 10.6, 9.7, 8.4, 6.5, 3.6, 0.0, -3.1, -5.9, -8.4, -10.9, -12.7, -14.3, -16.3, -17.9, -18.7, -19.8,
)
APS011_FIRST_DBM = -93.0
APS011_STEP_DB = 2.0


@dataclass(frozen=True)
class Material:
    """An obstacle material. fp_loss_db_per_m: first-path attenuation per metre crossed (the chord through the
    obstacle, so oblique crossings lose more); eps_r: relative permittivity, slab delay = chord (sqrt(eps_r) - 1)."""

    fp_loss_db_per_m: float
    eps_r: float


def _default_materials() -> dict[str, Material]:
    # Penetration losses of 3.5-6.5 GHz UWB measurements (wood and plasterboard 1-3 dB a sheet, concrete ~10 dB
    # per 10 cm, cubicle partitions 3-5 dB); permittivities of the usual building materials. Not fitted.
    return {
        "plywood": Material(fp_loss_db_per_m=70.0, eps_r=2.0),
        "drywall": Material(fp_loss_db_per_m=35.0, eps_r=1.5),  # two gypsum sheets on studs, mostly air
        "concrete": Material(fp_loss_db_per_m=90.0, eps_r=6.0),
        "partition": Material(fp_loss_db_per_m=60.0, eps_r=1.6),  # cubicle panel: fabric, board, frame
        "plastic_barrier": Material(fp_loss_db_per_m=35.0, eps_r=3.0),  # part-filled plastic roadblock
        "metal": Material(fp_loss_db_per_m=2000.0, eps_r=1.0),  # blocks: the first path diffracts around it
        "shelving": Material(fp_loss_db_per_m=8.0, eps_r=1.3),  # stocked racking: steel frame, cartons, air
    }


@dataclass(frozen=True)
class RadioProfile:
    """Parameters of the radio model. Units in the names; see PROFILE.md for what each does and its source."""

    # Radio configuration (IIoT19: channel 1, PRF 64 MHz, 110 kbps, preamble 1536).
    channel: int = 1
    prf_mhz: int = 64
    # Direct-path power at 1 m with both antennas at their best, dBm, and the path-loss exponent.
    p1m_dbm: float = -63.7
    path_loss_exponent: float = 2.0
    shadowing_std_db: float = 2.0
    shadowing_corr_m: float = 2.0
    # LoS multipath energy of the total over the direct path, dB: lognormal, median and log-sd, smooth in space.
    multipath_gain_median_db: float = 1.5
    multipath_gain_log_sd: float = 1.27
    multipath_corr_m: float = 0.6
    # Antenna pattern (DWM1000 chip antenna): loss along the antenna's own axis (body z) and behind the board
    # (body -x), dB; the share of the pattern loss the total power sees.
    pattern_axis_loss_db: float = 10.0
    pattern_back_loss_db: float = 5.8
    pattern_total_fraction: float = 0.63
    # Level estimates: white noise on RSS and FPPL, dB; the chip's compression above the knee (arduino-dw1000).
    rss_noise_db: float = 0.65
    fppl_noise_db: float = 0.75
    compress_levels: bool = True
    # Range bias terms, m.
    antenna_delay_offset_m: float = -0.011
    level_bias: bool = True  # APS011 bias versus received level
    # Bias per dB of the first-path-to-total ratio in the accumulator (PM before estimation noise): IIoT19's LoS
    # ranges read shorter the weaker the first path is against the whole CIR (-0.02 m/dB); NLoS ranges too.
    fp_ratio_bias_m_per_db: float = -0.025
    ground_bias_m: float = 0.10  # full merge of the floor reflection with the first path
    pulse_width_m: float = 0.6  # 2 ns at 500 MHz bandwidth
    multipath_bias_std_m: float = 0.017
    multipath_bias_corr_m: float = 0.3
    # NLoS: share of the first-path obstacle loss the total power sees; late detection of a weakened first path:
    # excess = late_at_10db_m (A_fp / 10 dB)^late_fp_loss_exponent exp(late_log_sd z + late_jitter_log_sd e),
    # z smooth in space, e per range.
    nlos_total_fraction: float = 0.67
    late_at_10db_m: float = 0.255
    late_fp_loss_exponent: float = 0.5
    late_log_sd: float = 0.76
    late_jitter_log_sd: float = 0.25
    late_corr_m: float = 0.5
    max_fp_loss_db: float = 40.0
    geometric_delay: bool = True  # slab and detour delays of obstacles and bodies
    # A person: a torso cylinder up to the shoulders and a narrower head; tissue all but stops the first path, which
    # creeps round the body (a detour) or over the shoulder.
    body_fp_loss_db_per_m: float = 45.0
    torso_radius_m: float = 0.19
    torso_top_m: float = 1.45
    head_radius_m: float = 0.10
    head_top_m: float = 1.75
    materials: Mapping[str, Material] = field(default_factory=_default_materials)
    # White range noise: sigma = sigma0 sqrt(1 + 10^((knee - FPPL) / 10)).
    range_noise_m: float = 0.021
    noise_knee_fppl_dbm: float = -106.0
    # Gross outliers: probability per range, and the uniform excess they add, m.
    outlier_prob: float = 0.0005
    outlier_min_m: float = 0.5
    outlier_max_m: float = 8.0
    # Dropouts: base rate, and a logistic rise as the first path nears the sensitivity.
    dropout_prob: float = 0.01
    sensitivity_fppl_dbm: float = -115.0
    sensitivity_width_db: float = 1.5
    # Range quantum, m (0: none).
    range_resolution_m: float = SPEED_OF_LIGHT_MPS * DW1000_TICK_S
    # RXPACC (preamble symbols accumulated) against FPPL, as IIoT19 shows: 295 at -82 dBm, x10 per 25 dB.
    rxpacc_ref: float = 295.0
    rxpacc_ref_fppl_dbm: float = -82.0
    rxpacc_db_per_decade: float = 25.0
    rxpacc_max: int = 1520
    rxpacc_log_sd: float = 0.1

    def __post_init__(self) -> None:
        if self.prf_mhz not in dw1000.A_DB:
            raise ValueError(f"prf_mhz must be one of {sorted(dw1000.A_DB)}, got {self.prf_mhz}")
        for name in ("path_loss_exponent", "pulse_width_m", "torso_radius_m", "head_radius_m", "rxpacc_db_per_decade"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        for name in ("shadowing_corr_m", "multipath_corr_m", "multipath_bias_corr_m", "late_corr_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if not 0.0 < self.torso_top_m < self.head_top_m:
            raise ValueError("need 0 < torso_top_m < head_top_m")
        for name in ("outlier_prob", "dropout_prob", "pattern_total_fraction", "nlos_total_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1]")

    def material(self, name: str) -> Material:
        try:
            return self.materials[name]
        except KeyError:
            raise ValueError(f"unknown material {name!r}; the profile knows {sorted(self.materials)}") from None

    def noiseless(self) -> "RadioProfile":
        """The same radio with every noise and every bias off: the range it reports is the true range."""
        return dataclasses.replace(
            self, level_bias=False, geometric_delay=False, sensitivity_fppl_dbm=-1e9, shadowing_std_db=0.0,
            multipath_gain_log_sd=0.0, rss_noise_db=0.0, fppl_noise_db=0.0, antenna_delay_offset_m=0.0,
            fp_ratio_bias_m_per_db=0.0, ground_bias_m=0.0, multipath_bias_std_m=0.0, late_at_10db_m=0.0,
            late_jitter_log_sd=0.0, range_noise_m=0.0, outlier_prob=0.0, dropout_prob=0.0, range_resolution_m=0.0,
            rxpacc_log_sd=0.0,
        )


DEFAULT_PROFILE = RadioProfile()


@dataclass(frozen=True, eq=False)
class LinkGeometry:
    """N tag-anchor measurements. range_m: (N,) true antenna-to-antenna distance. u_tag_body, u_anchor_body:
    (N, 3) unit vectors towards the other antenna, each in its own body frame (z: antenna axis, x: board front).
    h_tag_m, h_anchor_m: (N,) antenna heights above the floor; d_horizontal_m: (N,) horizontal distance."""

    range_m: NDArray[np.float64]
    u_tag_body: NDArray[np.float64]
    u_anchor_body: NDArray[np.float64]
    h_tag_m: NDArray[np.float64]
    h_anchor_m: NDArray[np.float64]
    d_horizontal_m: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Blockage:
    """What lies on each path. fp_loss_db: (N,) first-path loss of obstacles and bodies; excess_m: (N,) their
    geometric excess delay (slab delay, detour around a body); nlos: (N,) bool, the path's label."""

    fp_loss_db: NDArray[np.float64]
    excess_m: NDArray[np.float64]
    nlos: NDArray[np.bool_]

    @classmethod
    def clear(cls, n: int) -> "Blockage":
        return cls(np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool))


@dataclass(frozen=True, eq=False)
class FieldValues:
    """Standard-normal values of the environment's smooth fields at each measurement, (N,) each: shadowing,
    LoS multipath gain, multipath bias and late-detection scale."""

    shadow: NDArray[np.float64]
    multipath: NDArray[np.float64]
    multipath_bias: NDArray[np.float64]
    late: NDArray[np.float64]

    @classmethod
    def zeros(cls, n: int) -> "FieldValues":
        z = np.zeros(n)
        return cls(z, z, z, z)


@dataclass(frozen=True, eq=False)
class RadioOutput:
    """What the tag reports, (N,) each. received: False where the exchange failed (no line is printed).
    Powers in dBm are those the integer registers give; rxpacc etc. are the registers."""

    range_m: NDArray[np.float64]
    rss_dbm: NDArray[np.float64]
    fppl_dbm: NDArray[np.float64]
    fp_ampl1: NDArray[np.float64]
    fp_ampl2: NDArray[np.float64]
    fp_ampl3: NDArray[np.float64]
    cir_pwr: NDArray[np.float64]
    rxpacc: NDArray[np.float64]
    received: NDArray[np.bool_]
    outlier: NDArray[np.bool_]
    rsl_true_dbm: NDArray[np.float64]  # the actual received level, before the chip's estimate


def pattern_loss_db(u_body: NDArray[np.float64], *, axis_loss_db: float, back_loss_db: float) -> NDArray[np.float64]:
    """Antenna pattern loss towards unit directions u_body (N, 3) in the antenna's body frame, dB >= 0:
    ``axis_loss * cos^2(theta) + back_loss * (1 - cos(phi)) / 2 * sin^2(theta)``, theta from the body z axis,
    phi the azimuth from the board's front (body x)."""
    u = np.asarray(u_body, dtype=np.float64).reshape(-1, 3)
    uz2 = np.clip(u[:, 2] ** 2, 0.0, 1.0)
    h = np.hypot(u[:, 0], u[:, 1])
    cos_phi = np.divide(u[:, 0], h, out=np.ones_like(h), where=h > 1e-12)
    return axis_loss_db * uz2 + back_loss_db * 0.5 * (1.0 - cos_phi) * (1.0 - uz2)


def reported_level_dbm(true_dbm: NDArray[np.float64], prf_mhz: int) -> NDArray[np.float64]:
    """The chip's estimate of a received level: compressed above -88 dBm. Inverse of arduino-dw1000's
    correction ``p += (p + 88) k`` that :func:`calib.records.dw1000.rss_dbm` applies on request."""
    k = dw1000.HIGH_POWER_K[prf_mhz]
    knee = dw1000.HIGH_POWER_KNEE_DBM
    return np.where(true_dbm > knee, knee + (true_dbm - knee) / (1.0 + k), true_dbm)


def level_bias_m(rsl_dbm: NDArray[np.float64], prf_mhz: int) -> NDArray[np.float64]:
    """APS011 range bias (reported minus true), m, at the received level; flat beyond the table's ends."""
    table = APS011_PRF64_500MHZ_CM if prf_mhz == 64 else APS011_PRF16_500MHZ_CM
    levels = APS011_FIRST_DBM + APS011_STEP_DB * np.arange(len(table))
    return np.interp(rsl_dbm, levels, np.asarray(table)) / 100.0


def ground_merge(geom: LinkGeometry, pulse_width_m: float) -> NDArray[np.float64]:
    """How far the floor reflection merges into the first path, 0..1: 1 - (its extra path length) / pulse."""
    d_h = geom.d_horizontal_m
    extra = np.hypot(d_h, geom.h_tag_m + geom.h_anchor_m) - np.hypot(d_h, geom.h_tag_m - geom.h_anchor_m)
    return np.clip(1.0 - extra / pulse_width_m, 0.0, 1.0)


def measure(
    profile: RadioProfile,
    geom: LinkGeometry,
    block: Blockage,
    fields: FieldValues,
    rng: np.random.Generator,
) -> RadioOutput:
    """Simulate N range exchanges. Random draws come from ``rng`` in a fixed order, so a seed fixes the output."""
    p = profile
    n = len(geom.range_m)
    d = np.asarray(geom.range_m, dtype=np.float64)
    prf = p.prf_mhz
    # Draw every per-measurement variate up front, whatever the profile, so that switching one term off leaves
    # the others' draws unchanged.
    e_rss, e_fp, e_rng, e_late, e_rx = rng.standard_normal((5, n))
    u_out, u_out_val, u_drop = rng.random((3, n))
    amp_split = rng.standard_normal((2, n))

    pat = {"axis_loss_db": p.pattern_axis_loss_db, "back_loss_db": p.pattern_back_loss_db}
    l_pat = pattern_loss_db(geom.u_tag_body, **pat) + pattern_loss_db(geom.u_anchor_body, **pat)
    a_fp = np.minimum(np.asarray(block.fp_loss_db, dtype=np.float64), p.max_fp_loss_db)
    a_tot = p.nlos_total_fraction * a_fp
    base = p.p1m_dbm - 10.0 * p.path_loss_exponent * np.log10(np.maximum(d, 0.05)) + p.shadowing_std_db * fields.shadow
    m_gain = p.multipath_gain_median_db * np.exp(p.multipath_gain_log_sd * fields.multipath)
    fp_true = base - l_pat - a_fp
    rsl_true = base + m_gain - p.pattern_total_fraction * l_pat - a_tot

    if p.compress_levels:
        rss_acc = reported_level_dbm(rsl_true, prf)
        fp_acc = reported_level_dbm(fp_true, prf)
    else:
        rss_acc, fp_acc = rsl_true, fp_true
    rss_est = rss_acc + p.rss_noise_db * e_rss
    fp_est = fp_acc + p.fppl_noise_db * e_fp

    bias = np.full(n, p.antenna_delay_offset_m)
    if p.level_bias:
        bias += level_bias_m(rsl_true, prf)
    # The leading-edge detector works on the same saturating accumulator the level estimates come from.
    bias += p.fp_ratio_bias_m_per_db * (rss_acc - fp_acc)
    bias += p.ground_bias_m * ground_merge(geom, p.pulse_width_m)
    bias += p.multipath_bias_std_m * fields.multipath_bias
    late = p.late_at_10db_m * (a_fp / 10.0) ** p.late_fp_loss_exponent
    late = late * np.exp(p.late_log_sd * fields.late + p.late_jitter_log_sd * e_late)
    excess = late + (np.asarray(block.excess_m, dtype=np.float64) if p.geometric_delay else 0.0)
    sigma = p.range_noise_m * np.sqrt(1.0 + 10.0 ** ((p.noise_knee_fppl_dbm - fp_true) / 10.0))
    rng_m = d + bias + excess + sigma * e_rng
    outlier = u_out < p.outlier_prob
    rng_m = np.where(outlier, d + p.outlier_min_m + (p.outlier_max_m - p.outlier_min_m) * u_out_val, rng_m)
    if p.range_resolution_m > 0:
        rng_m = np.round(rng_m / p.range_resolution_m) * p.range_resolution_m

    z = (p.sensitivity_fppl_dbm - fp_true) / p.sensitivity_width_db
    p_drop = p.dropout_prob + (1.0 - p.dropout_prob) / (1.0 + np.exp(-np.clip(z, -60.0, 60.0)))
    received = u_drop >= p_drop

    # Registers: RXPACC from the first-path level; then CIR_PWR and FP_AMPL1..3 (16-bit) from the estimates.
    rxpacc = p.rxpacc_ref * 10.0 ** ((p.rxpacc_ref_fppl_dbm - fp_est) / p.rxpacc_db_per_decade)
    rxpacc = np.clip(np.round(rxpacc * np.exp(p.rxpacc_log_sd * e_rx)), 16, p.rxpacc_max)
    cir = np.clip(np.round(dw1000.cir_pwr_for(rss_est, rxpacc, prf)), 1, 65535)
    sum_sq = dw1000.fp_ampl_sum_sq_for(fp_est, rxpacc, prf)
    # IIoT19 amplitude shares: F1/F2 about 0.74 and F3/F2 about 0.80, each spread ~30 %.
    w1 = 0.74 * np.exp(0.3 * amp_split[0])
    w3 = 0.80 * np.exp(0.2 * amp_split[1])
    scale = np.sqrt(sum_sq / (w1 * w1 + 1.0 + w3 * w3))
    f1 = np.clip(np.round(scale * w1), 0, 65535)
    f2 = np.clip(np.round(scale), 1, 65535)
    f3 = np.clip(np.round(scale * w3), 0, 65535)
    rss_rep = dw1000.rss_dbm(cir, rxpacc, prf)
    fp_rep = dw1000.fppl_dbm(f1, f2, f3, rxpacc, prf)
    return RadioOutput(rng_m, rss_rep, fp_rep, f1, f2, f3, cir, rxpacc, received, outlier, rsl_true)
