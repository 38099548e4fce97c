"""``fv-train synth ... --ray`` and ``fv-train register ... --ray`` on a real local Ray instance
(2 CPUs, started once for the module) write the same files as the local path."""

import json
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from synthetic import find_ict_prior_dir  # noqa: E402

from fv_training.cli import main  # noqa: E402
from fv_training.ray_pool import ray_imap  # noqa: E402

ICT = find_ict_prior_dir()
needs_ict = pytest.mark.skipif(ICT is None, reason="the ICT prior (../shared/data) is not available")


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def test_ray_imap_keeps_the_order_and_raises_the_jobs_error():
    def _square(x):  # a closure: shipped by value (the workers cannot import test modules)
        if x == 3:
            raise ValueError("three is refused")
        return x * x

    assert list(ray_imap(_square, [5, 1, 4, 2, 0], "")) == [25, 1, 16, 4, 0]
    with pytest.raises(ValueError, match="three is refused"):
        list(ray_imap(_square, [1, 3, 2], ""))
    assert list(ray_imap(_square, [], "")) == []


def _files(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@needs_ict
def test_synth_and_register_on_ray_write_the_local_files(tmp_path):
    synth = ["synth", "coarse", "--prior", str(ICT), "--n", "2", "--impl", "numpy", "--frames", "2"]
    assert main([*synth, "-o", str(tmp_path / "c_local")]) == 0
    assert main([*synth, "-o", str(tmp_path / "c_ray"), "--ray"]) == 0
    local = _files(tmp_path / "c_local")
    assert sorted(local) == ["manifest.json", "samples/c00000.npz", "samples/c00001.npz"]
    assert _files(tmp_path / "c_ray") == local  # byte for byte

    data = str(tmp_path / "c_local")
    assert main(["register", data, "-o", str(tmp_path / "r_local")]) == 0
    # an interrupted Ray run: the first sample is there, only the second is registered now
    assert main(["register", data, "-o", str(tmp_path / "r_ray"), "--limit", "1", "--ray"]) == 0
    first = (tmp_path / "r_ray" / "samples" / "c00000.npz").stat().st_mtime_ns
    assert main(["register", data, "-o", str(tmp_path / "r_ray"), "--ray"]) == 0
    assert (tmp_path / "r_ray" / "samples" / "c00000.npz").stat().st_mtime_ns == first
    a, b = _files(tmp_path / "r_local"), _files(tmp_path / "r_ray")
    assert sorted(a) == sorted(b) == ["manifest.json", "samples/c00000.npz", "samples/c00001.npz", "summary.json",
                                      "timings.jsonl"]
    for name in ("manifest.json", "samples/c00000.npz", "samples/c00001.npz"):
        assert a[name] == b[name], name  # byte for byte: the wall-clock timings are in timings.jsonl
    timings = [json.loads(line) for line in b["timings.jsonl"].decode().splitlines()]
    assert [t["name"] for t in timings] == ["c00000", "c00001"] and all(t["seconds_nicp"] > 0 for t in timings)
    sa, sb = (json.loads(s["summary.json"]) for s in (a, b))
    assert sa["samples"] == sb["samples"] == 2 and sa["failures"] == sb["failures"] == {}
    for key in ("error_mean_mm", "error_p95_mm_median", "surface_error_mean_mm"):
        assert sa["splits"]["train"][key] == sb["splits"]["train"][key]


@needs_ict
def test_detailed_synth_on_ray_resumes_and_writes_the_local_files(tmp_path):
    import shutil

    synth = ["synth", "detailed", "--prior", str(ICT), "--n-train", "1", "--n-test", "0", "--grid-width", "40",
             "--grid-height", "48", "--texture-size", "32", "--pore-resolution", "64"]
    assert main([*synth, "-o", str(tmp_path / "local")]) == 0
    local = _files(tmp_path / "local")
    assert len(local) == 1 + 21
    # interrupted after 4 of the person's 21 scans: the other 17 are one job of one actor
    (tmp_path / "ray" / "samples").mkdir(parents=True)
    shutil.copy(tmp_path / "local" / "manifest.json", tmp_path / "ray")
    for name in sorted(local)[1:5]:
        shutil.copy(tmp_path / "local" / name, tmp_path / "ray" / name)
    assert main([*synth, "-o", str(tmp_path / "ray"), "--ray"]) == 0
    assert _files(tmp_path / "ray") == local  # byte for byte


def test_ray_refuses_scan_files_and_a_swallowed_input(tmp_path, caplog):
    scan = tmp_path / "scan.ply"
    scan.write_text("ply\n")
    assert main(["register", str(scan), "-o", str(tmp_path / "out"), "--ray"]) == 1
    assert "--ray registers a dataset folder" in caplog.text
    caplog.clear()
    assert main(["register", "--ray", str(tmp_path), str(tmp_path), "-o", str(tmp_path / "out")]) == 1
    assert "put --ray after the inputs" in caplog.text
