"""The ``fv-train`` command line: user mistakes give one clear message and exit 1."""

from __future__ import annotations

import pytest

from fv_training.cli import main


@pytest.mark.parametrize("argv, message", [
    (["synth", "detailed", "-o", "{tmp}/d", "--n-train", "0", "--n-test", "0"], "n-train"),
    (["synth", "coarse", "-o", "{tmp}/c", "--n", "0"], "n"),
    (["register", "{tmp}/missing.ply", "-o", "{tmp}/r"], "no such file"),
    (["register", "{tmp}", "-o", "{tmp}/r"], "not a dataset folder"),
    (["register", "{tmp}/x.ply", "-o", "{tmp}/r", "--min-landmarks", "1"], "min-landmarks"),
    (["base", "-o", "{tmp}/m.npz", "--ablation", "--prior", "{tmp}"], "--ablation needs --from-registered"),
    (["base", "-o", "{tmp}/m.npz", "--prior", "{tmp}"], "lacks"),
])
def test_user_mistakes_exit_1_with_a_message(argv, message, tmp_path, caplog):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 1
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and message in errors[0]
    assert not (tmp_path / "r").exists() and not (tmp_path / "m.npz").exists()


def test_synth_then_resume_reports_the_skipped_samples(tmp_path, caplog):
    from synthetic import find_ict_prior_dir

    ICT = find_ict_prior_dir()
    if ICT is None:
        pytest.skip("the ICT prior (../shared/data) is not available")
    argv = ["synth", "detailed", "-o", str(tmp_path / "d"), "--prior", str(ICT), "--n-train", "1", "--n-test", "0",
            "--grid-width", "64", "--grid-height", "80", "--texture-size", "64", "--pore-resolution", "128"]
    assert main(argv) == 0
    assert len(list((tmp_path / "d/samples").glob("*.npz"))) == 21
    caplog.clear()
    assert main(argv) == 0
    assert any("21 already there" in r.getMessage() for r in caplog.records)


def test_every_dataclass_option_has_its_docstring_as_help():
    import dataclasses

    from fv_training.models.base_model import BaseBuildConfig
    from fv_training.cli import attribute_docs
    from fv_training.synth.coarse_capture import CoarseConfig
    from fv_training.synth.detailed_scan import DetailedConfig
    from fv_training.models.paper_base_model import PaperBaseConfig
    from fv_training.registration import RegisterConfig

    for cls in (BaseBuildConfig, PaperBaseConfig, CoarseConfig, DetailedConfig, RegisterConfig):
        docs = attribute_docs(cls)
        assert not [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)], cls.__name__
        assert not any("``" in text for text in docs.values())
    assert attribute_docs(RegisterConfig)["uv_size"].startswith("side of the UV grid of step 5")


def test_register_help_shows_the_option_descriptions(capsys):
    with pytest.raises(SystemExit):
        main(["register", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--uv-size UV_SIZE side of the UV grid" in out and "(default 256)" in out
