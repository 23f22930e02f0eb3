"""The shared progress line: drawn on a terminal only, once per whole percent."""

from __future__ import annotations

import io

from companion.progress import progress_printer, scaled


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_quiet_in_a_pipe_and_when_disabled() -> None:
    assert progress_printer("x", True, io.StringIO()) is None
    assert progress_printer("x", False, _Tty()) is None


def test_redrawn_per_percent_and_finished_with_a_newline() -> None:
    out = _Tty()
    show = progress_printer("replay", True, out)
    assert show is not None
    for f in (0.0, 0.001, 0.5, 0.501, 1.2):
        show(f)
    assert out.getvalue() == "\rreplay:   0 %\rreplay:  50 %\rreplay: 100 %\n"


def test_scaled_maps_a_stage_into_the_whole() -> None:
    seen: list[float] = []
    stage = scaled(seen.append, 0.5, 0.75)
    assert stage is not None
    stage(0.0)
    stage(1.0)
    stage(2.0)
    assert seen == [0.5, 0.75, 0.75]
    assert scaled(None, 0.0, 1.0) is None
