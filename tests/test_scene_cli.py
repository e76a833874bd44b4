"""`snakefly scene ...` as a user runs it: a real process, real files."""

import subprocess
import sys
from pathlib import Path

import pytest

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def snakefly(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "snakefly", *args], capture_output=True, text=True, timeout=120)


def test_list_names_the_four_scenes() -> None:
    result = snakefly("scene", "list")
    assert result.returncode == 0, result.stderr
    assert [line.split()[0] for line in result.stdout.splitlines()] == ["train", "ts1", "ts2", "ts3"]


def test_plot_and_render_write_pngs(tmp_path: Path) -> None:
    plot = tmp_path / "ts3.png"
    result = snakefly("scene", "plot", "ts3", "-o", str(plot))
    assert result.returncode == 0, result.stderr
    assert plot.read_bytes().startswith(PNG_MAGIC)

    depth = tmp_path / "depth.png"
    result = snakefly("scene", "render", "ts3", "--at", "2,0,5", "--yaw", "0", "-o", str(depth))
    assert result.returncode == 0, result.stderr
    assert depth.read_bytes().startswith(PNG_MAGIC)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["scene", "render", "ts1", "--at", "4.8,0.3,5", "-o", "x.png"], "is inside obstacles[0] (hex_prism)"),
        (["scene", "render", "ts1", "--at", "2,0", "-o", "x.png"], "expected three finite numbers X,Y,Z"),
        (["scene", "render", "ts1", "--at", "2,0,5", "--hfov", "200", "-o", "x.png"], "hfov_deg = 200.0"),
        (["scene", "plot", "nosuchscene", "-o", "x.png"], "unknown mission 'nosuchscene'"),
    ],
)
def test_user_mistakes_exit_2_without_traceback(args: list[str], message: str, tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "snakefly", *args], capture_output=True, text=True,
                            cwd=tmp_path, timeout=120)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_keygen_writes_an_owner_only_key_and_refuses_to_overwrite(tmp_path: Path) -> None:
    key = tmp_path / "link.key"
    result = snakefly("keygen", str(key))
    assert result.returncode == 0, result.stderr
    assert len(bytes.fromhex(key.read_text().strip())) == 32
    assert key.stat().st_mode & 0o077 == 0
    again = snakefly("keygen", str(key))
    assert again.returncode == 2 and "already exists" in again.stderr
