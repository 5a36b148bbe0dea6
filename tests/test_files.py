"""Input files: a path that is not a regular file is refused saying what it is (a folder, a FIFO,
a symbolic link loop, ...), never as "no such file", and nothing is opened that could block."""

import os

import numpy as np
import pytest

from coopctl import files, gainfile, scenario
from coopctl.errors import ConfigError


@pytest.fixture
def kinds(tmp_path):
    """{expected wording: path} for each kind of path that is not a readable regular file."""
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    loop = tmp_path / "loop.toml"
    os.symlink(loop, loop)
    dangling = tmp_path / "dangling.toml"
    os.symlink(tmp_path / "gone.toml", dangling)
    return {"is a folder": folder, "is not a regular file (a FIFO)": fifo, "is a symbolic link loop": loop,
            "is a symbolic link to a missing file": dangling, "no such file": tmp_path / "missing.toml",
            "is not a regular file (a character device)": "/dev/null"}


def test_unreadable_says_what_the_path_is(kinds, tmp_path):
    for wording, path in kinds.items():
        assert files.unreadable(path).startswith(wording), (path, files.unreadable(path))
        with pytest.raises(ConfigError, match="gains") as e:
            files.check_readable(path, "gains")
        assert wording in str(e.value) and str(path) in str(e.value)
    ok = tmp_path / "ok.toml"
    ok.write_text("")
    link = tmp_path / "link.toml"
    os.symlink(ok, link)
    assert files.unreadable(ok) is None and files.check_readable(link, "gains") == link  # a link to a file is a file


def test_loaders_say_what_the_path_is(kinds, tmp_path):
    npz = tmp_path / "run.npz"
    files.save_npz(npz, {"x": np.zeros(3)})
    assert files.npz_shapes(npz, "RUN.npz") == {"x": ((3,), np.dtype(np.float64))}
    loaders = [lambda p: files.read_bytes(p, "what"), lambda p: files.read_json(p, "what"),
               lambda p: files.npz_shapes(p, "what"), lambda p: scenario.read_toml(p, "what"), gainfile.load_gains]
    for wording, path in kinds.items():
        for load in loaders:  # a FIFO is never opened: none of these blocks
            with pytest.raises(ConfigError) as e:
                load(path)
            assert wording.lower() in str(e.value).lower(), (load, path, str(e.value))


def test_a_scenario_or_study_that_is_not_a_file_says_what_it_is(tmp_path):
    """Defect 7 of issue 36: a folder, a FIFO or a link loop given as a scenario or a study was
    reported as 'no such file'."""
    import os

    import pytest

    from coopctl import load_scenario, study
    from coopctl.errors import ConfigError

    folder = tmp_path / "dir.toml"
    folder.mkdir()
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    loop = tmp_path / "loop.toml"
    loop.symlink_to(loop)
    for path, said in ((folder, "is a folder"), (fifo, "FIFO"), (loop, "link loop")):
        for load in (load_scenario, study.resolve):
            with pytest.raises(ConfigError, match=said):
                load(str(path))
    with pytest.raises(ConfigError, match="no such file or bundled scenario"):
        load_scenario(str(tmp_path / "missing"))
