"""A short run of tools/fuzz_inputs.py (the long one, >= 100,000 inputs, is in the README)."""

from __future__ import annotations

import importlib.util
import sys

from companion.config import Config
from tests.conftest import ROOT

# tools/ is not a package: load the script as a module (registered, for its dataclasses).
_spec = importlib.util.spec_from_file_location("fuzz_inputs", ROOT / "tools" / "fuzz_inputs.py")
assert _spec is not None and _spec.loader is not None
fuzz_inputs = importlib.util.module_from_spec(_spec)
sys.modules["fuzz_inputs"] = fuzz_inputs
_spec.loader.exec_module(fuzz_inputs)

SHORT_RUN = 2000



def test_fuzz_short_run_finds_nothing(default_cfg: Config) -> None:
    # Derandomized: the same 2,000 inputs every run (the long run in tools/ explores).
    tally, _ = fuzz_inputs.fuzz(fuzz_inputs.fuzz_config(default_cfg), SHORT_RUN, derandomize=True)
    assert tally.cases >= SHORT_RUN
    # The run reached every stage, not only the parser.
    assert tally.messages > 0 and tally.bad_packets > 0 and tally.grid_samples > 0 and tally.filter_runs > 0
    assert {"non_finite", "time_range", "shape"} <= set(tally.malformed)


def test_generated_cases_are_reproducible() -> None:
    for kind in fuzz_inputs.KINDS:
        assert fuzz_inputs.make_case(kind, 7, 5) == fuzz_inputs.make_case(kind, 7, 5)


def test_fix_crc_makes_a_mutated_frame_decodable() -> None:
    from companion.mavlink.dialect import companion as dialect

    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = bytearray(mav.attitude_encode(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(mav))
    frame[14] ^= 0x40  # a payload byte: the CRC no longer matches
    rx = dialect.MAVLink(None)
    rx.robust_parsing = True
    bad = rx.parse_char(bytes(frame))
    assert bad is not None and bad.get_type() == "BAD_DATA"
    fuzz_inputs._fix_crc(frame)
    msg = dialect.MAVLink(None).parse_char(bytes(frame))
    assert msg is not None and msg.get_type() == "ATTITUDE"


def test_fc_reboot_to_time_zero_gives_no_negative_times(default_cfg: Config) -> None:
    """Found by the fuzzer: a coherent stream whose FC (and array) time restarts at 0 gave
    negative output times (fixed in the clock path; kept as a regression case)."""
    pipeline = fuzz_inputs.Pipeline(fuzz_inputs.fuzz_config(default_cfg), False)
    pipeline.run([data for data, _ in fuzz_inputs.make_case("stream", 0, 6)], fuzz_inputs.Tally())


def test_fc_time_going_back_below_zero_gives_no_negative_times(default_cfg: Config) -> None:
    """Found by the fuzzer (100,000-input run): the FC and array times start at 0, then go back
    5 s, stuck at 0 from there (a sender clamping its clock); the grid block after the restart
    was mapped to FC times of -132.8 ms, which no output stamp (uint64) can carry."""
    pipeline = fuzz_inputs.Pipeline(fuzz_inputs.fuzz_config(default_cfg), False)
    pipeline.run([data for data, _ in fuzz_inputs.make_case("stream", 854, 10)], fuzz_inputs.Tally())


def test_delay_estimate_survives_a_degenerate_stream(default_cfg: Config) -> None:
    """Found by the fuzzer: a crash (traceback), whatever the fuzzer's own invariants say."""
    pipeline = fuzz_inputs.Pipeline(fuzz_inputs.fuzz_config(default_cfg), False)
    pipeline._step = lambda tally: pipeline.pipe.advance()  # type: ignore[method-assign,assignment,return-value]
    pipeline.run([data for data, _ in fuzz_inputs.make_case("stream", 37917, 9)], fuzz_inputs.Tally())
