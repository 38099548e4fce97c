"""Loading a bundle: the happy path and each validation error."""

import json
import os

import numpy as np
import pytest

from fv_runtime import BundleError, load_bundle
from fv_runtime.contract import MANIFEST_NAME, Names


def rewrite_manifest(bundle, mutate):
    path = bundle / MANIFEST_NAME
    d = json.loads(path.read_text())
    mutate(d)
    path.write_text(json.dumps(d))


def test_tiny_bundle_loads_and_its_graph_checks(bundle_copy):
    b = load_bundle(bundle_copy)
    b.check_graphs()
    assert b.manifest.dims["n_shape"] == 6
    assert b.array(Names.SHAPE_BASIS).dtype == np.float16
    assert len(b.sha256) == 64
    with pytest.raises(ValueError):
        b.array(Names.SHAPE_BASIS)[0, 0] = 1  # arrays are read-only


def test_missing_directory_and_manifest(tmp_path):
    with pytest.raises(BundleError, match="does not exist"):
        load_bundle(tmp_path / "nope")
    with pytest.raises(BundleError, match="no manifest.json"):
        load_bundle(tmp_path)


def test_missing_file(bundle_copy):
    (bundle_copy / "arrays" / "tex_std.npy").unlink()
    with pytest.raises(BundleError, match="lacks file.*arrays/tex_std.npy"):
        load_bundle(bundle_copy)


def test_extra_file(bundle_copy):
    (bundle_copy / "notes.txt").write_text("hello")
    with pytest.raises(BundleError, match="does not list: notes.txt"):
        load_bundle(bundle_copy)


def test_sha256_mismatch(bundle_copy):
    path = bundle_copy / "arrays" / "mean_shape.npy"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256 of arrays/mean_shape.npy"):
        load_bundle(bundle_copy)


def test_unknown_contract_major(bundle_copy):
    rewrite_manifest(bundle_copy, lambda d: d.update(contract_version="7.0"))
    with pytest.raises(BundleError, match="contract version 7.0 is not supported"):
        load_bundle(bundle_copy)


def test_file_name_escaping_the_directory(bundle_copy):
    def mutate(d):
        d["arrays"]["uv"]["file"] = "../uv.npy"
        d["files"]["../uv.npy"] = d["files"].pop("arrays/uv.npy")

    rewrite_manifest(bundle_copy, mutate)
    with pytest.raises(BundleError, match="escapes the bundle directory"):
        load_bundle(bundle_copy)


def test_symlink_out_of_the_bundle(bundle_copy, tmp_path):
    outside = tmp_path / "outside.npy"
    outside.write_bytes((bundle_copy / "arrays" / "uv.npy").read_bytes())
    (bundle_copy / "arrays" / "uv.npy").unlink()
    os.symlink(outside, bundle_copy / "arrays" / "uv.npy")
    with pytest.raises(BundleError, match="outside the bundle"):
        load_bundle(bundle_copy)


def test_graph_inputs_differ_from_manifest(bundle_copy):
    rewrite_manifest(bundle_copy, lambda d: d["graphs"]["base_forward"]["inputs"][0].update(name="identity"))
    b = load_bundle(bundle_copy)
    with pytest.raises(BundleError, match="inputs are \\['shape', 'exp', 'tex'\\] but the manifest says"):
        b.check_graphs()


def test_graph_input_shape_differs_from_manifest(bundle_copy):
    rewrite_manifest(bundle_copy, lambda d: d["graphs"]["base_forward"]["inputs"][0].update(shape=["n_exp"]))
    with pytest.raises(BundleError, match="input shape is float32\\[6\\] but the manifest says float32\\[4\\]"):
        load_bundle(bundle_copy).check_graphs()


def test_graph_metadata_names_another_graph(bundle_copy):
    def mutate(d):
        d["graphs"]["other"] = d["graphs"].pop("base_forward")

    rewrite_manifest(bundle_copy, mutate)
    with pytest.raises(BundleError, match="says it is graph 'base_forward'"):
        load_bundle(bundle_copy).check_graphs()


def test_array_header_differs_from_manifest(bundle_copy):
    rewrite_manifest(bundle_copy, lambda d: d["arrays"]["mean_shape"].update(dtype="float16"))
    with pytest.raises(BundleError, match="array mean_shape: mean_shape.npy holds float32"):
        load_bundle(bundle_copy)


def test_sessions_made_once_across_threads_and_preloaded(tiny_bundle_dir, monkeypatch):
    import threading
    import time

    import onnxruntime as ort

    made, real = [], ort.InferenceSession

    def slow_session(path, *args, **kwargs):  # a slow build, so that the threads overlap
        made.append(os.path.basename(path))
        time.sleep(0.2)
        return real(path, *args, **kwargs)

    monkeypatch.setattr(ort, "InferenceSession", slow_session)
    b = load_bundle(tiny_bundle_dir)
    got = []
    threads = [threading.Thread(target=lambda: got.append(b.session(Names.BASE_FORWARD))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 4 and all(s is got[0] for s in got) and len(made) == 1  # one session, made once
    fresh = load_bundle(tiny_bundle_dir)
    fresh.preload(["no_such_graph", Names.BASE_FORWARD]).join()  # one that cannot load is left for session()
    assert len(made) == 2 and Names.BASE_FORWARD in fresh._sessions
    fresh.session(Names.BASE_FORWARD)
    assert len(made) == 2  # the preloaded session, not another
    with pytest.raises(BundleError, match="no graph 'no_such_graph'"):
        fresh.session("no_such_graph")


def test_an_exit_while_graphs_preload_waits_for_the_one_being_built_instead_of_aborting():
    import subprocess
    import sys

    code = ("import time\nfrom fv_runtime.bundle import load_bundle\nb = load_bundle(None)\n"
            "big = sorted(b.manifest.graphs, key=lambda n: -(b.root / b.manifest.graphs[n].file).stat().st_size)[:6]\n"
            "b.preload(big)\ntime.sleep(0.3)\nraise SystemExit(3)\n")
    for _ in range(2):  # onnxruntime aborted the process (134) when the interpreter ended under a build
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert r.returncode == 3, r.stderr[-500:]
