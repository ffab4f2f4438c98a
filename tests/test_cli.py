"""Command line smoke tests (run in-process through ``ibmgpu.cli.main``)."""

from ibmgpu.cli import bundled_scene_path, main


def test_info_lists_backends(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    for line in ("numpy", "warp", "taichi"):
        assert any(row.split()[:2] == [line, "cpu"] for row in out.splitlines() if row.startswith("  ")), line


def test_demo_reports_the_bundled_scene(capsys):
    assert (bundled_scene_path() / "dinoSR_par.txt").is_file()
    assert (bundled_scene_path() / "SOURCE.txt").is_file() and (bundled_scene_path() / "README.txt").is_file()
    assert main(["demo", "--backend", "numpy"]) == 0
    assert "16 cameras loaded" in capsys.readouterr().out


def test_bad_scene_is_a_clear_error(tmp_path, capsys):
    assert main(["demo", str(tmp_path / "missing")]) == 2
    assert "scene folder not found" in capsys.readouterr().err
