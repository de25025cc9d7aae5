"""Progress of long commands (tcsm.client.progress): a bar on a terminal, plain lines otherwise."""

from __future__ import annotations

import io
import re

from tcsm.client.progress import Progress


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_without_a_terminal_it_prints_a_plain_line_every_tenth_and_at_the_end():
    stream = io.StringIO()
    with Progress(50, "tcsm eval", "episode", stream=stream) as bar:
        for k in range(50):
            bar.update()
            if k == 20:
                bar.set_postfix_str("psm: stateless")
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue()
    assert [int(re.match(r"tcsm eval: (\d+)/50 episodes", line).group(1)) for line in lines] == [
        5,
        10,
        15,
        20,
        25,
        30,
        35,
        40,
        45,
        50,
    ]
    assert lines[-1].startswith("tcsm eval: 50/50 episodes (100%), ") and lines[-1].endswith(
        ", psm: stateless"
    )
    assert bar.n == 50


def test_big_steps_print_one_line_each_and_close_prints_once():
    stream = io.StringIO()
    bar = Progress(1000, "store 0.05 m", "voxel", stream=stream)
    bar.update(450)
    bar.update(10)  # still in the same tenth
    bar.update(540)
    bar.close()
    bar.close()
    assert [line.split(",")[0] for line in stream.getvalue().splitlines()] == [
        "store 0.05 m: 450/1000 voxels (45%)",
        "store 0.05 m: 1000/1000 voxels (100%)",
    ]


def test_on_a_terminal_it_draws_a_bar_and_disabled_it_says_nothing():
    terminal = Terminal()
    with Progress(4, "ingest", "frame", stream=terminal) as bar:
        bar.update(4)
    assert "\r" in terminal.getvalue() and "4/4" in terminal.getvalue()
    quiet = io.StringIO()
    with Progress(4, "ingest", "frame", stream=quiet, enabled=False) as bar:
        bar.update(4)
    assert quiet.getvalue() == "" and bar.n == 4
