"""``nftorch bench``: a real subcommand whose own parser reads the words after it.

Global options come first (``nftorch --threads 2 bench --quick``); the bench's options, ``--help``
included, are the bench's.
"""

from __future__ import annotations

import pytest

from nftorch import cli


def test_bench_help_after_global_options_is_the_bench_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--threads", "1", "bench", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: nftorch bench") and "--quick" in out and "--only" in out


def test_bench_gets_its_arguments_after_the_global_options(monkeypatch):
    import nftorch.bench

    seen = []
    monkeypatch.setattr(nftorch.bench, "main", lambda argv: seen.append(list(argv)) or 7)
    assert cli.main(["--threads", "2", "bench", "--quick", "--only", "e2e"]) == 7
    assert cli.main(["bench"]) == 7
    assert seen == [["--threads", "2", "--quick", "--only", "e2e"], ["--threads", "1"]]


def test_bench_options_are_checked_by_the_bench(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--threads", "1", "bench", "--only", "no-such-section"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'no-such-section'" in capsys.readouterr().err


def test_unknown_options_are_still_refused(capsys):
    for argv in (["--bogus", "bench"], ["field", "--out", "x.png", "--bogus"]):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(argv)
        assert exit_info.value.code == 2
        assert "unrecognized arguments: --bogus" in capsys.readouterr().err
