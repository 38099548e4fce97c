"""When a fit folder counts as complete (what ``fit --ray`` skips when it resumes)."""

import json

from fv_runtime.fit_job import is_complete

CONFIG = {"seed": 0, "stages": "base", "landmark_iterations": 15, "refine_landmarks": True}
SHA = "ab" * 32


def _folder(path, image="a.jpg", sha=SHA, config=CONFIG, files=("mesh.obj", "mesh.glb")):
    path.mkdir(parents=True)
    (path / "params.json").write_text(json.dumps({"image": image, "bundle_sha256": sha, "config": config}))
    for f in files:
        (path / f).write_text("x")
    return path


def test_complete_only_with_the_same_image_bundle_options_and_files(tmp_path):
    out = _folder(tmp_path / "a")
    assert is_complete(out, "a.jpg", SHA, CONFIG, ("obj", "glb"))
    assert is_complete(out, "a.jpg", SHA, dict(CONFIG), ("obj",))
    assert not is_complete(out, "a.png", SHA, CONFIG, ("obj",))  # another photo of the same stem
    assert not is_complete(out, "a.jpg", "cd" * 32, CONFIG, ("obj",))  # another bundle
    assert not is_complete(out, "a.jpg", SHA, {**CONFIG, "landmark_iterations": 16}, ("obj",))
    (out / "mesh.glb").unlink()
    assert not is_complete(out, "a.jpg", SHA, CONFIG, ("obj", "glb"))  # a format it lacks
    assert not is_complete(tmp_path / "missing", "a.jpg", SHA, CONFIG, ("obj",))
    (out / "params.json").write_text("{ cut short")
    assert not is_complete(out, "a.jpg", SHA, CONFIG, ("obj",))
    (out / "params.json").write_text("[1, 2]")
    assert not is_complete(out, "a.jpg", SHA, CONFIG, ("obj",))


def test_all_faces_needs_every_face_folder(tmp_path):
    out = tmp_path / "group"
    for k in (1, 2):
        _folder(out / f"face{k}", image="group.jpg")
    assert is_complete(out, "group.jpg", SHA, CONFIG, ("obj",), all_faces=True)
    assert not is_complete(out, "group.jpg", SHA, CONFIG, ("obj",))  # a single-face folder is not there
    (out / "face2" / "mesh.obj").unlink()
    assert not is_complete(out, "group.jpg", SHA, CONFIG, ("obj",), all_faces=True)
    _folder(tmp_path / "gap" / "face2", image="group.jpg")  # face1 missing
    assert not is_complete(tmp_path / "gap", "group.jpg", SHA, CONFIG, ("obj",), all_faces=True)
    assert not is_complete(tmp_path / "empty", "group.jpg", SHA, CONFIG, ("obj",), all_faces=True)
