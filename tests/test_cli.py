"""The command line reads like its docs: every subcommand listed with a sentence."""

from __future__ import annotations

import re
from pathlib import Path

from typer.testing import CliRunner

from server.cli import app

runner = CliRunner()


def _commands(help_text: str) -> dict[str, str]:
    rows = re.findall(r"│ (\w[\w-]*)\s{2,}(.+?)\s*│", help_text.split("Commands")[-1])
    return dict(rows)


def test_top_level_help_lists_every_subcommand() -> None:
    result = runner.invoke(app, ["--help"], terminal_width=120)
    assert result.exit_code == 0
    commands = _commands(result.output)
    assert {"serve", "sim"} <= set(commands)
    for name, sentence in commands.items():
        assert len(sentence.split()) >= 4, (name, sentence)


def test_sim_help_and_scenes() -> None:
    result = runner.invoke(app, ["sim", "--help"], terminal_width=120)
    assert result.exit_code == 0
    assert {"snapshot", "scenes"} <= set(_commands(result.output))
    result = runner.invoke(app, ["sim", "scenes"])
    assert result.exit_code == 0
    assert "light_20x" in result.output and "base" in result.output


def test_serve_rejects_unknown_backend() -> None:
    result = runner.invoke(app, ["serve", "--backend", "ros"])
    assert result.exit_code != 0
    assert "unknown backend" in result.output


def test_serve_rejects_a_missing_weights_file(tmp_path: Path) -> None:
    result = runner.invoke(app, ["serve", "--weights", str(tmp_path / "nope.pt"), "--data-dir", str(tmp_path / "d")])
    assert result.exit_code != 0 and "no weights file" in result.output
    assert not (tmp_path / "d").exists()  # refused before anything was written


def test_serve_refuses_a_port_in_use_before_starting_the_robot_or_printing_a_url(tmp_path: Path) -> None:
    import socket

    with socket.socket() as other:  # another console, say, already listening there
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        result = runner.invoke(app, ["serve", "--port", str(port), "--data-dir", str(tmp_path / "d")])
    assert result.exit_code == 2, result.output
    said = re.sub(r"[\s│╭╮╰╯─]+", " ", result.output)  # the message as one line, out of typer's box
    assert f"cannot listen on 127.0.0.1:{port}" in said and "--port" in said
    assert "token=" not in result.output and not (tmp_path / "d").exists()  # no URL to the other server, no files


def test_max_side_applies_to_either_detector() -> None:
    """`detector eval --max-side N` compares both detectors on the same input size (the colour baseline once
    quietly kept 1280 px, which made "at 640 px" comparisons unfair to the learned detector)."""
    from perception.cli import make_detector

    assert make_detector("color", None, 416).max_side_px == 416  # type: ignore[attr-defined]
    assert make_detector("berrynet", None, 416).max_side_px == 416  # type: ignore[attr-defined]


def test_harvest_names_a_missing_weights_file(tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["harvest", "--out", str(tmp_path), "--trials", "1", "--weights", str(tmp_path / "none.pt")]
    )
    assert result.exit_code != 0
    assert "no weights file" in result.output
    assert not (tmp_path / "results.json").exists()


def test_the_console_prints_urls_a_browser_can_open() -> None:
    """On one address, that address; on every interface (``--host 0.0.0.0``, for a tablet on the tunnel's wifi),
    this machine's own and its network addresses, never 0.0.0.0, which no browser elsewhere can open."""
    import ipaddress

    from server.cli import console_urls

    assert console_urls("127.0.0.1", 8000, "tok") == ["http://127.0.0.1:8000/?token=tok"]
    assert console_urls("::1", 8080, "tok") == ["http://[::1]:8080/?token=tok"]
    urls = console_urls("0.0.0.0", 8000, "tok")
    assert urls[0] == "http://127.0.0.1:8000/?token=tok" and len(set(urls)) == len(urls)
    for url in urls[1:]:
        address = url.removeprefix("http://").split(":")[0]
        assert not ipaddress.ip_address(address).is_loopback and not ipaddress.ip_address(address).is_unspecified
        assert url.endswith(":8000/?token=tok")


def test_serve_refuses_a_data_directory_another_console_holds(tmp_path: Path) -> None:
    """Two consoles on one data directory would share its token and calibration files, and each would end the
    other's running trial as left over: the second is refused before its robot starts, naming the first's pid."""
    from server.cli import LOCK_FILE, hold_data_dir

    first = hold_data_dir(tmp_path / "d")
    assert not isinstance(first, str)
    try:
        result = runner.invoke(app, ["serve", "--port", "0", "--data-dir", str(tmp_path / "d")])
        assert result.exit_code == 2, result.output
        said = re.sub(r"[\s│╭╮╰╯─]+", " ", result.output)  # the message as one line, out of typer's box
        assert "is in use by another console (pid" in said and "--data-dir" in said and "token=" not in said
    finally:
        first.close()
    assert (tmp_path / "d" / LOCK_FILE).read_text().strip().isdigit()  # the holder wrote its pid
    again = hold_data_dir(tmp_path / "d")  # free once the first console is gone
    assert not isinstance(again, str)
    again.close()
