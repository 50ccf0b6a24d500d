"""Assertions shared by the CLI tests."""


def one_error_line(stderr: str, *words: str) -> None:
    """``stderr`` is exactly one ``nftorch: error:`` line, no traceback, containing every word."""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("nftorch: error:"), stderr
    assert "Traceback" not in stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
