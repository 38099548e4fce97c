"""The manifest schema: round trip and every validation error."""

import json

import pytest

from fv_runtime.contract import (
    CONTRACT_VERSION, ArraySpec, BundleError, GraphSpec, Manifest, TensorSpec, check_relative_path,
)

SHA = "0" * 64


def small_manifest(**changes) -> Manifest:
    kw = dict(
        contract_version=CONTRACT_VERSION,
        model={"name": "m", "units": "cm"},
        dims={"n_vertices": 4, "n_shape": 2},
        arrays={"mean_shape": ArraySpec("arrays/mean_shape.npy", "float32", ("n_vertices", 3))},
        graphs={"g": GraphSpec("g.onnx", "forward", (TensorSpec("shape", "float32", ("n_shape",)),),
                               (TensorSpec("vertices", "float32", ("n_vertices", 3)),))},
        files={"arrays/mean_shape.npy": SHA, "g.onnx": SHA, "LICENSE.txt": SHA},
        licences=("LICENSE.txt",),
        provenance={"seed": 3},
    )
    kw.update(changes)
    return Manifest(**kw)


def test_round_trip_is_exact_and_deterministic():
    m = small_manifest()
    text = m.to_json()
    back = Manifest.from_json(text)
    assert back == m
    assert back.to_json() == text
    assert back.resolve_shape(("n_vertices", 3), "x") == (4, 3)


def edit(mutate) -> str:
    d = json.loads(small_manifest().to_json())
    mutate(d)
    return json.dumps(d)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("graphs"), "lacks graphs"),
        (lambda d: d.update(contract_version="2.0"), "not supported"),
        (lambda d: d.update(contract_version="one"), "MAJOR.MINOR"),
        (lambda d: d["dims"].update(n_shape=-1), "non-negative"),
        (lambda d: d["files"].update({"g.onnx": "xyz"}), "sha256"),
        (lambda d: d["files"].pop("g.onnx"), "not listed"),
        (lambda d: d["arrays"]["mean_shape"].update(shape=["n_faces", 3]), "not declared"),
        (lambda d: d["arrays"]["mean_shape"].update(dtype="float64"), "dtype"),
        (lambda d: d["graphs"]["g"].update(role="backward"), "role"),
        (lambda d: d["graphs"]["g"].update(inputs=[]), "non-empty"),
        (lambda d: d["graphs"]["g"]["inputs"][0].update(name="1x"), "identifier"),
        (lambda d: d["files"].update({"manifest.json": SHA}), "list itself"),
        (lambda d: d.update(licences="LICENSE.txt"), "licences"),
    ],
)
def test_invalid_manifests_are_refused_with_a_message(mutate, message):
    with pytest.raises(BundleError, match=message):
        Manifest.from_json(edit(mutate))


def test_not_json():
    with pytest.raises(BundleError, match="not valid JSON"):
        Manifest.from_json("{nope")


@pytest.mark.parametrize("path", ["../x.npy", "/etc/passwd", "a/../../b", "a\\b", "C:/x", "~/x", "./a"])
def test_paths_that_escape_or_are_not_normal_are_refused(path):
    with pytest.raises(BundleError):
        check_relative_path(path, "test")


def test_escaping_file_in_manifest_is_refused():
    def mutate(d):
        d["graphs"]["g"]["file"] = "../g.onnx"
        d["files"]["../g.onnx"] = SHA

    with pytest.raises(BundleError, match="escapes the bundle directory"):
        Manifest.from_json(edit(mutate))


def arkit_manifest(names=None, dtype="float16", shape=("n_arkit", "n_coords"), n_arkit=None, info=True, array=True):
    from fv_runtime.contract import ArkitNames

    names = list(ArkitNames.ALL) if names is None else names
    m = small_manifest()
    arrays = {**m.arrays, **({"arkit_shapes": ArraySpec("arrays/arkit_shapes.npy", dtype, shape)} if array else {})}
    return small_manifest(
        model={**m.model, **({"arkit": {"names": names}} if info else {})},
        dims={**m.dims, "n_coords": 12, "n_exp": 3, "n_arkit": len(names) if n_arkit is None else n_arkit},
        arrays=arrays, files={**m.files, "arrays/arkit_shapes.npy": SHA})


def test_arkit_part_round_trips_and_is_optional():
    from fv_runtime.contract import ArkitNames

    m = arkit_manifest()
    assert Manifest.from_json(m.to_json()) == m
    assert Manifest.from_json(arkit_manifest(names=["jawOpen", "tongueOut"]).to_json()).model["arkit"]["names"] == [
        "jawOpen", "tongueOut"]
    assert len(ArkitNames.ALL) == len(set(ArkitNames.ALL)) == 52
    older = json.loads(small_manifest().to_json())
    older["contract_version"] = "1.2"  # a bundle from before the readout: valid, without one
    assert "arkit" not in Manifest.from_json(json.dumps(older)).model


@pytest.mark.parametrize("kw, message", [
    ({"info": False}, "needs both"),
    ({"array": False}, "needs both"),
    ({"names": []}, "non-empty list"),
    ({"names": ["jawOpen", "smile"]}, "not ARKit blendshape names"),
    ({"names": ["jawOpen", "jawOpen"]}, "distinct and in ARKit's order"),
    ({"names": ["tongueOut", "jawOpen"]}, "distinct and in ARKit's order"),
    ({"n_arkit": 51}, "dims n_arkit must be 52"),
    ({"dtype": "float32"}, "must be float16"),
    ({"shape": ("n_arkit", "n_exp")}, "must be float16"),
])
def test_inconsistent_arkit_part_is_refused(kw, message):
    with pytest.raises(BundleError, match=message):
        Manifest.from_json(arkit_manifest(**kw).to_json())
