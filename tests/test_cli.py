"""The `whleaper` command (the README's main job) and its figure."""

import re

import pytest

from whleaper.cli import main


@pytest.mark.slow
def test_pendulum_command_prints_the_pendulum_and_gains_at_each_pose(capsys, tmp_path):
    png = tmp_path / "core.png"
    assert main(["pendulum", "--check", "20", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    nominal = next(line for line in out.splitlines() if line.startswith("nominal"))
    # hip height 0.523 m, 11.2 kg above the wheels, l_p 0.427 m (see the pendulum tests)
    assert "0.523m" in nominal and "11.20kg" in nominal and "0.427m" in nominal
    error = float(re.search(r"random poses: ([0-9.]+) %", out).group(1))
    assert error < 2.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_urdf_command_regenerates_an_identical_urdf(tmp_path):
    from whleaper.model.params import DEFAULT_URDF_FILE
    out = tmp_path / "whleaper.urdf"
    assert main(["urdf", "--out", str(out)]) == 0
    assert out.read_text() == DEFAULT_URDF_FILE.read_text()


def test_certs_command_makes_the_bundles_and_refuses_a_bad_name(tmp_path, capsys):
    assert main(["certs", str(tmp_path), "--host", "robot.local", "--operator", "alice", "--observer", "bob"]) == 0
    out = capsys.readouterr().out
    for name in ("robot", "operator-alice", "observer-bob"):
        assert {p.name for p in (tmp_path / name).iterdir()} == {"ca.pem", "cert.pem", "key.pem"}
        assert str(tmp_path / name) in out
    assert (tmp_path / "ca" / "ca.key").is_file()
    assert main(["certs", str(tmp_path), "--operator", "a b"]) == 2
    assert "name 'a b'" in capsys.readouterr().err
