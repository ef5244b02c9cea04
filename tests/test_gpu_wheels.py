"""benchmarks/gpu_wheels.py: MJX's test models leave the wheel, everything else stays byte for byte."""

import os
import runpy
import zipfile

import pytest

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")


@pytest.fixture(scope="module")
def gw():
    return runpy.run_path(os.path.join(BENCH, "gpu_wheels.py"))


def _wheel(path, members):
    with zipfile.ZipFile(path, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)


def test_slim_drops_test_data_and_its_record_lines_only(tmp_path, gw):
    w = tmp_path / "mujoco_mjx-9.9-py3-none-any.whl"
    record = ("mujoco/mjx/__init__.py,sha256=a,3\nmujoco/mjx/test_data/a.xml,sha256=b,4\n"
              "mujoco/mjx/test_data/sub/b.xml,sha256=c,2\nmujoco_mjx-9.9.dist-info/RECORD,,\n")
    _wheel(w, {"mujoco/mjx/__init__.py": "x=1", "mujoco/mjx/test_data/a.xml": "<a/>",
               "mujoco/mjx/test_data/sub/b.xml": "<b/>", "mujoco_mjx-9.9.dist-info/RECORD": record})
    assert gw["slim"](w) == 2
    with zipfile.ZipFile(w) as z:
        assert z.namelist() == ["mujoco/mjx/__init__.py", "mujoco_mjx-9.9.dist-info/RECORD"]
        assert z.read("mujoco/mjx/__init__.py") == b"x=1"
        assert z.read("mujoco_mjx-9.9.dist-info/RECORD").decode() == (
            "mujoco/mjx/__init__.py,sha256=a,3\nmujoco_mjx-9.9.dist-info/RECORD,,\n")
    before = w.read_bytes()
    assert gw["slim"](w) == 0 and w.read_bytes() == before  # a second pass leaves the file as it is
    assert not list(tmp_path.glob("*.tmp"))


def test_an_empty_folder_and_a_broken_wheel_are_one_line_errors(tmp_path, gw):
    with pytest.raises(SystemExit, match="no wheels in"):
        gw["main"](["--dest", str(tmp_path), "--no-download"])
    (tmp_path / "broken-1.0-py3-none-any.whl").write_bytes(b"not a zip")
    with pytest.raises(SystemExit, match="broken-1.0-py3-none-any.whl is not a wheel"):
        gw["main"](["--dest", str(tmp_path), "--no-download"])
    assert [p.name for p in tmp_path.iterdir()] == ["broken-1.0-py3-none-any.whl"]  # nothing written
