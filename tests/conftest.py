"""Shared fixtures."""

import pytest


@pytest.fixture(scope="module", autouse=True)
def isolated_cache(tmp_path_factory):
    """Keep keto's rebuildable files (part meshes, decompositions) out of the user's home.

    Set in the environment, so worker processes and subprocesses inherit it.
    """
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("KETO_CACHE_DIR", str(tmp_path_factory.mktemp("keto-cache")))
        yield


def one_error_line(capsys) -> str:
    """stderr holds exactly one line, ``keto: error: ...``, and no traceback."""
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("keto: error: "), err
    assert "Traceback" not in err
    return lines[0]
