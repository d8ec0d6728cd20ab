"""Constants of the ``dw1000-measured`` noise preset, fitted from real DW1000 data.

Stage: pure constants for :mod:`uwb_companion.sim.noise`.

Fitted by ``benchmarks/fit_noise.py`` (run: ``.venv/bin/python benchmarks/fit_noise.py``) from the
UTIL static identification tests (Zhao et al., IJRR 2024; Bitcraze LPS, DWM1000 modules), read
from ``../shared/data/util/util_static`` (not redistributed). Its output on 2026-12-13:

    LOS (angleT1, distT1, distT6, distT12 pooled, per-test median removed), n = 7912:
      robust σ_TDoA = 10.38 ticks, std 11.20, P(|r| > 3 robust σ) = 0.0135
      mixture fit (TDoA): core σ = 10.17 ticks, tail fraction = 0.0505, tail mean = 15.5 ticks
      => per reception: σ = 7.19 ticks (3.37 cm), late tail q = 0.0252 with mean 15.5 ticks
      per-test bias (median): +9.8, -12.0, -10.9, +16.9 ticks; RMS 12.7 => per reception 9.0
      RX - first-path power (LOS): mean 15.3 dB, std 3.5 dB
    NLOS (metal-anTag-data1, metal plate between anchor 1 and the tag), n = 2698:
      median excess 45.5 ticks (21.4 cm), robust σ 13.34, 5/95 % = 25.5/65.5 ticks
      gross errors (> 8 robust σ): fraction 0.0044, up to 1488 ticks
      excess delay Gamma (LOS core removed): mean 45.4, std 7.4, shape k = 37.27, θ = 1.22 ticks
      fraction of the blocked link's receptions showing an excess > 3 LOS σ_TDoA: 0.894
      RX - first-path power (NLOS link): mean 25.1 dB, std 1.5 dB
    SUMMARY.txt (24 LOS tests, only 4 with CSVs): per-test bias RMS 5.9 cm (8.9 ticks per
      reception); median std 5.1 cm; angleT5, angleT9, angleT11 have std > 15 cm (gross LOS
      outliers absent from the 4 CSVs: the LOS tail here is probably light).

Per-reception figures are the TDoA ones / √2 (scatter) or / 2 (tail fraction): a TDoA is the
difference of two independent receptions. The NLOS fraction of a scene is not a property of the
chip: it stays a configuration knob (``[sim].nlos_fraction``); the data gives the *size* of the
NLOS delay once a link is blocked. The geometry/orientation-dependent bias (LINK_BIAS_TICKS) is
systematic; it is applied only when ``[sim].orientation_bias_ticks`` asks for it.
"""

from __future__ import annotations

from typing import Final

SIGMA_TICKS: Final = 7.19
"""Gaussian core of one reception's timestamp error, ticks (3.37 cm)."""
TAIL_FRACTION: Final = 0.0252
"""Probability that a LOS reception is detected late (exponential tail)."""
TAIL_MEAN_TICKS: Final = 15.5
"""Mean of that late-detection delay, ticks."""
LINK_BIAS_TICKS: Final = 9.0
"""RMS of the static geometry/orientation-dependent bias per reception, ticks (4.2 cm)."""
NLOS_SHAPE: Final = 37.27
"""Gamma shape of the NLOS excess delay."""
NLOS_SCALE_TICKS: Final = 1.22
"""Gamma scale of the NLOS excess delay, ticks (mean 45.4 ticks = 21.3 cm)."""
NLOS_GROSS_FRACTION: Final = 0.0044
"""Probability that an NLOS reception carries a gross error U(0, NLOS_GROSS_MAX_TICKS)."""
NLOS_GROSS_MAX_TICKS: Final = 1488.0
FP_DIFF_LOS_DB: Final = (15.3, 3.5)
"""RX level minus first-path power on LOS receptions: mean, std (dB)."""
FP_DIFF_NLOS_DB: Final = (25.1, 1.5)
"""The same on NLOS receptions."""
RX_POWER_1M_DBM: Final = -63.0
"""Not fitted (UTIL has no absolute level): free space at 6.5 GHz (channel 5, 48.7 dB at 1 m)
for the DW1000's -41.3 dBm/MHz over 500 MHz (-14.3 dBm)."""
