"""TI mmWave chirp configurations: the mmWave SDK `.cfg` and mmWave Studio's `*.mmwave.json`.

Both describe the same things; this module reads either into a `TiCapture`: the chirp profile,
the chirps of one loop with their TX, the loops and the frame period, the enabled RX, the ADC
format, and (from a board's antenna description) the radar profile of radar/profile.py.

What is honoured and what is refused (docs/import.md):
- complex ADC output only (`adcCfg` adcOutputFmt 1 or 2, `adcbufCfg` adcOutputFmt 0); real output
  is refused, since the DSP needs I and Q;
- `adcbufCfg` sampleSwap 1 and chanInterleave 1, the mmWave SDK demos' setting, whose DCA1000
  stream is the layout of TI's SWRA581 (I words before Q words, RX blocks per chirp); other values
  are refused rather than guessed;
- one TX per chirp (TDM-MIMO); a chirp with several TX bits (BPM or simultaneous TX) is refused;
- one profile for every chirp of the frame.

Field order of the `.cfg` lines (mmWave SDK user guide):
  channelCfg rxMask txMask cascading
  adcCfg numADCBits adcOutputFmt
  adcbufCfg subFrameIdx adcOutputFmt sampleSwap chanInterleave chirpThreshold
  profileCfg id startFreqGHz idleUs adcStartUs rampEndUs txPower txPhase slopeMHzPerUs txStartUs
             numAdcSamples sampleRateKsps hpf1 hpf2 rxGain
  chirpCfg startIdx endIdx profileId startFreqVar slopeVar idleVar adcStartVar txMask
  frameCfg chirpStart chirpEnd numLoops numFrames periodMs triggerSelect triggerDelayMs
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from radar.profile import ProfileError, RadarProfile, VirtualElement, board_array

__all__ = ["TiCapture", "ConfigError", "read_config", "parse_cfg", "parse_mmwave_json"]


class ConfigError(ValueError):
    """A chirp configuration that cannot be read, or describes a capture we cannot decode."""


@dataclass(frozen=True)
class TiCapture:
    """What a TI chirp configuration says about a capture (units: SI)."""

    source: str
    rx_mask: int
    start_freq_hz: float           # at the start of the ramp
    idle_s: float
    adc_start_s: float
    ramp_end_s: float
    slope_hz_per_s: float
    samples: int
    sample_rate_hz: float
    chirp_tx: tuple[int, ...]      # the TX index of each chirp of one loop
    n_loops: int
    n_frames: int                  # 0 = until stopped
    frame_period_s: float
    complex_output: bool = True
    sample_swap: int = 1
    chan_interleave: int = 1
    adc_bits: int = 16

    @property
    def rx(self) -> tuple[int, ...]:
        """The enabled RX, in the order the capture stores them."""
        return tuple(i for i in range(8) if self.rx_mask >> i & 1)

    @property
    def n_rx(self) -> int:
        return len(self.rx)

    @property
    def chirp_period_s(self) -> float:
        return self.idle_s + self.ramp_end_s

    @property
    def words_per_frame(self) -> int:
        """int16 words of one frame in a raw DCA1000 capture of complex samples."""
        return self.samples * self.n_rx * len(self.chirp_tx) * self.n_loops * 2

    def check_decodable(self) -> None:
        """Raise ConfigError for what the DCA1000 reader does not decode (module docstring)."""
        if not self.complex_output:
            raise ConfigError(f"{self.source}: the ADC output is real; only complex (I/Q) captures are supported")
        if self.sample_swap != 1 or self.chan_interleave != 1:
            raise ConfigError(f"{self.source}: adcbufCfg sampleSwap={self.sample_swap} chanInterleave="
                              f"{self.chan_interleave} is not supported (only 1 1, the mmWave SDK demos' setting, "
                              "whose stream layout is documented)")
        if self.adc_bits != 16:
            raise ConfigError(f"{self.source}: {self.adc_bits}-bit ADC words are not supported (16 only)")

    def profile(self, board: str | Path, name: str | None = None) -> RadarProfile:
        """The radar profile of this capture on `board` (a shipped name or a YAML file)."""
        array = board_array(board)
        data_rx = {phys: i for i, phys in enumerate(self.rx)}
        used_tx = set(self.chirp_tx)
        elements = tuple(VirtualElement(int(e["tx"]), data_rx[int(e["rx"])], float(e["p_y"]), float(e.get("p_z", 0)))
                         for e in array["elements"] if int(e["tx"]) in used_tx and int(e["rx"]) in data_rx)
        missing_tx = used_tx - {int(e["tx"]) for e in array["elements"]}
        if missing_tx:
            raise ConfigError(f"{self.source}: the chirps use TX {sorted(missing_tx)}, which board "
                              f"{array.get('name', board)!r} does not describe")
        # The sampled band starts adcStartTime into the ramp.
        start = self.start_freq_hz + self.slope_hz_per_s * self.adc_start_s
        try:
            return RadarProfile(name=name or str(array.get("name", board)), samples_per_chirp=self.samples,
                                sample_rate_hz=self.sample_rate_hz, slope_hz_per_s=self.slope_hz_per_s,
                                start_freq_hz=start, frame_period_s=self.frame_period_s,
                                tx_order=self.chirp_tx, n_loops=self.n_loops, n_rx=self.n_rx,
                                chirp_period_s=self.chirp_period_s, elements=elements)
        except ProfileError as exc:
            raise ConfigError(f"{self.source}: {exc}") from None


def _tx_of(mask: int, where: str) -> int:
    if mask <= 0 or mask & (mask - 1):
        raise ConfigError(f"{where}: TX mask {mask:#x} enables {bin(mask).count('1')} TX; only one TX per chirp "
                          "(TDM-MIMO) is supported")
    return mask.bit_length() - 1


def _int(v: Any) -> int:
    """An integer written as 15, "15" or "0xF" (mmWave Studio writes masks as hex strings)."""
    return int(v, 0) if isinstance(v, str) else int(v)


def _chirp_tx(chirp_ranges: list[tuple[int, int, int]], first: int, last: int, where: str) -> tuple[int, ...]:
    out = []
    for c in range(first, last + 1):
        hits = [tx for a, b, tx in chirp_ranges if a <= c <= b]
        if not hits:
            raise ConfigError(f"{where}: frame chirp {c} has no chirpCfg")
        out.append(_tx_of(hits[-1], f"{where}: chirp {c}"))
    return tuple(out)


def parse_cfg(text: str, source: str = "<cfg>") -> TiCapture:
    """A mmWave SDK `.cfg` (CLI commands, one per line; `%` starts a comment)."""
    lines: dict[str, list[list[str]]] = {}
    for raw in text.splitlines():
        line = raw.split("%", 1)[0].strip()
        if line:
            cmd, *args = line.split()
            lines.setdefault(cmd, []).append(args)

    def one(cmd: str, n: int) -> list[str]:
        if cmd not in lines:
            raise ConfigError(f"{source}: no `{cmd}` line")
        args = lines[cmd][-1]
        if len(args) < n:
            raise ConfigError(f"{source}: `{cmd}` has {len(args)} values, expected at least {n}")
        return args

    try:
        ch = one("channelCfg", 2)
        prof = one("profileCfg", 11)
        frame = one("frameCfg", 5)
        adc = lines.get("adcCfg", [["2", "1"]])[-1]
        buf = lines.get("adcbufCfg", [["-1", "0", "1", "1", "1"]])[-1]
        chirps = [(int(a[0]), int(a[1]), _int(a[7])) for a in lines.get("chirpCfg", []) if len(a) >= 8]
        if not chirps:
            raise ConfigError(f"{source}: no complete `chirpCfg` line")
        profile_ids = {int(a[2]) for a in lines.get("chirpCfg", []) if len(a) >= 8}
        if len(lines["profileCfg"]) > 1 or profile_ids - {int(prof[0])}:
            raise ConfigError(f"{source}: several chirp profiles; one profile for every chirp is supported")
        return TiCapture(
            source=source, rx_mask=_int(ch[0]), start_freq_hz=float(prof[1]) * 1e9, idle_s=float(prof[2]) * 1e-6,
            adc_start_s=float(prof[3]) * 1e-6, ramp_end_s=float(prof[4]) * 1e-6,
            slope_hz_per_s=float(prof[7]) * 1e12, samples=int(prof[9]), sample_rate_hz=float(prof[10]) * 1e3,
            chirp_tx=_chirp_tx(chirps, int(frame[0]), int(frame[1]), source), n_loops=int(frame[2]),
            n_frames=int(frame[3]), frame_period_s=float(frame[4]) * 1e-3,
            complex_output=int(adc[1]) in (1, 2) and (len(buf) < 2 or int(buf[1]) == 0),
            sample_swap=int(buf[2]) if len(buf) > 2 else 1, chan_interleave=int(buf[3]) if len(buf) > 3 else 1,
            adc_bits={0: 12, 1: 14, 2: 16}.get(int(adc[0]), -1))
    except (ValueError, IndexError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{source}: malformed value ({exc})") from None


def parse_mmwave_json(data: dict[str, Any], source: str = "<mmwave.json>") -> TiCapture:
    """mmWave Studio's `*.mmwave.json` (the first device of `mmWaveDevices`)."""
    try:
        dev = data["mmWaveDevices"][0]
        rf = dev["rfConfig"]
        profiles = rf["rlProfiles"]
        if len(profiles) != 1:
            raise ConfigError(f"{source}: {len(profiles)} chirp profiles; one profile for every chirp is supported")
        p = profiles[0]["rlProfileCfg_t"]
        fr = rf["rlFrameCfg_t"]
        chirps = [(_int(c["rlChirpCfg_t"]["chirpStartIdx"]), _int(c["rlChirpCfg_t"]["chirpEndIdx"]),
                   _int(c["rlChirpCfg_t"]["txEnable"])) for c in rf["rlChirps"]]
        fmt = rf.get("rlAdcOutCfg_t", {}).get("fmt", {})
        raw = dev.get("rawDataCaptureConfig", {}).get("rlDevDataFmtCfg_t", {})
        # Studio's iqSwapSel 0 is the layout the SDK demos get with sampleSwap 1 (I before Q).
        swap = 1 if _int(raw.get("iqSwapSel", 0)) == 0 else 0
        interleave = _int(raw.get("chInterleave", 1))
        return TiCapture(
            source=source, rx_mask=_int(rf["rlChanCfg_t"]["rxChannelEn"]),
            start_freq_hz=float(p["startFreqConst_GHz"]) * 1e9, idle_s=float(p["idleTimeConst_usec"]) * 1e-6,
            adc_start_s=float(p["adcStartTimeConst_usec"]) * 1e-6, ramp_end_s=float(p["rampEndTime_usec"]) * 1e-6,
            slope_hz_per_s=float(p["freqSlopeConst_MHz_usec"]) * 1e12, samples=_int(p["numAdcSamples"]),
            sample_rate_hz=float(p["digOutSampleRate"]) * 1e3,
            chirp_tx=_chirp_tx(chirps, _int(fr["chirpStartIdx"]), _int(fr["chirpEndIdx"]), source),
            n_loops=_int(fr["numLoops"]), n_frames=_int(fr["numFrames"]),
            frame_period_s=float(fr["framePeriodicity_msec"]) * 1e-3,
            complex_output=_int(fmt.get("b2AdcOutFmt", 1)) in (1, 2), sample_swap=swap, chan_interleave=interleave,
            adc_bits={0: 12, 1: 14, 2: 16}.get(_int(fmt.get("b2AdcBits", 2)), -1))
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{source}: not a readable mmWave Studio configuration "
                          f"({type(exc).__name__}: {exc})") from None


def read_config(path: str | Path) -> TiCapture:
    """A `.cfg` or `*.json` chirp configuration file."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read the configuration ({exc})") from None
    if p.suffix.lower() == ".json":
        try:
            return parse_mmwave_json(json.loads(text), str(p))
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{p}: not valid JSON ({exc})") from None
    return parse_cfg(text, str(p))
