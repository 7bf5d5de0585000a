"""Progress off a terminal: whole lines, in order with the messages between them."""

from __future__ import annotations

from air_embodied import progress


def test_off_a_terminal_each_update_is_one_whole_line(capsys):
    b = progress.bar(3, "air on tall_box", "view", initial=1)
    assert isinstance(b, progress.LineProgress)  # pytest's captured stderr is no terminal
    b.set_postfix(refresh=False, psnr="27.31")
    b.update(1)
    progress.write("  air: a decision")
    b.update(0)  # nothing happened: no line
    b.update(1)
    b.close()
    out = capsys.readouterr()
    lines = out.err.splitlines()
    assert "\r" not in out.err and len(lines) == 2
    assert lines[0].startswith("air on tall_box: 2/3 views (") and lines[0].endswith(", psnr=27.31")
    assert lines[1].startswith("air on tall_box: 3/3 views (")
    assert out.out == "  air: a decision\n"


def test_track_counts_an_item_once_it_is_handled(capsys):
    seen = []
    for x in progress.track(iter("ab"), 2, "bench", "episode"):
        seen.append((x, capsys.readouterr().err.count("\n")))  # lines written before handling x
    assert seen == [("a", 0), ("b", 1)]
    assert capsys.readouterr().err.startswith("bench: 2/2 episodes")


def test_a_disabled_bar_writes_nothing(capsys):
    b = progress.bar(5, "x", "view", disable=True)
    b.update(2)
    b.close()
    assert capsys.readouterr().err == ""
