"""Physical constants shared by every package (CODATA exact values)."""

from __future__ import annotations

#: Speed of light in vacuum [m/s] (exact, SI definition).
SPEED_OF_LIGHT_MPS: float = 299_792_458.0

#: Boltzmann constant times the reference temperature T0 = 290 K expressed as the
#: conventional thermal noise density -174 dBm/Hz [W/Hz] (docs/conventions.md, "Propagation and signals", fixes -174).
NOISE_PSD_REF_DBM_HZ: float = -174.0


def dbm_to_w(power_dbm: float) -> float:
    """Convert a power in dBm to watts."""
    return float(10.0 ** ((power_dbm - 30.0) / 10.0))


def db_to_lin(value_db: float) -> float:
    """Convert a power ratio in dB to linear scale."""
    return float(10.0 ** (value_db / 10.0))
