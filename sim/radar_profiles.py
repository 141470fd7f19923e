"""The radars the simulator can synthesise (`radarlabel simulate --radar-profile NAME`, docs/sim.md).

* `paper`: the paper's corner radar (radar.profile.paper_profile: 1024 samples, 32 RX, one chirp),
  with RadarConfig's link budget as it always was.
* `awr1843boost`: a TI AWR1843BOOST in TDM-MIMO (TX0 then TX2, 16 loops, 4 RX, 256 samples at
  10 Msps), read from the mmWave SDK configuration shipped in sim/profiles/awr1843boost.cfg (the
  same file an exported DCA1000 capture carries) with the board's antenna file
  radar/boards/awr1843boost.yaml. Its link budget takes the AWR1843 datasheet's transmit power
  and receiver noise figure; the antenna pattern, losses and ADC scaling are the paper radar's.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from radar.profile import RadarProfile, paper_profile
from sim.radar_model import RadarConfig
from store.ti_config import read_config

__all__ = ["SIM_PROFILES", "PROFILES_DIR", "UnknownProfile", "sim_profile", "radar_config", "profile_cfg_path"]

PROFILES_DIR = Path(__file__).resolve().parent / "profiles"
SIM_PROFILES = ("paper", "awr1843boost")

# The AWR1843 datasheet (its headline figures): 12 dBm output power per TX, receiver noise figure 14 dB in
# the 76-77 GHz band (15 dB at 77-81 GHz). The complex-1x IF filter passes up to about 0.9 of
# the sample rate, which ends the useful range before the aliasing limit c fs / (2 S).
AWR1843_TX_POWER_DBM = 12.0
AWR1843_NOISE_FIGURE_DB = 14.0
COMPLEX_IF_FRACTION = 0.9


class UnknownProfile(ValueError):
    """A --radar-profile name the simulator does not ship."""


def _check(name: str) -> None:
    if name not in SIM_PROFILES:
        raise UnknownProfile(f"unknown radar profile {name!r}; the simulator knows: {', '.join(SIM_PROFILES)}")


def profile_cfg_path(name: str) -> Path:
    """The mmWave SDK .cfg a board profile is built from."""
    _check(name)
    return PROFILES_DIR / f"{name}.cfg"


def sim_profile(name: str) -> RadarProfile:
    """The radar profile the simulator synthesises for `name` (raises UnknownProfile)."""
    _check(name)
    if name == "paper":
        return paper_profile()
    return read_config(profile_cfg_path(name)).profile(name)


def radar_config(name: str) -> RadarConfig:
    """The RadarConfig (link budget + profile) of a simulated radar (module docstring)."""
    if name == "paper":
        _check(name)
        return RadarConfig()
    prof = sim_profile(name)
    return dataclasses.replace(RadarConfig(), profile=prof, tx_power_dbm=AWR1843_TX_POWER_DBM,
                               noise_figure_db=AWR1843_NOISE_FIGURE_DB,
                               max_range_m=COMPLEX_IF_FRACTION * prof.max_range_m)
