"""The command line reads like its docs: every subcommand listed with a sentence."""

from __future__ import annotations

import re
from pathlib import Path

from typer.testing import CliRunner

from server.cli import app

# Wide enough that typer's box never breaks a long temporary path in two (pytest-xdist's folders are longer).
runner = CliRunner(env={"COLUMNS": "400"})


def _said(output: str) -> str:
    return re.sub(r"[\s│╭╮╰╯─]+", " ", output)  # the message as one line, out of typer's box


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
    said = _said(result.output)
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
        said = _said(result.output)
        assert "is in use by another console (pid" in said and "--data-dir" in said and "token=" not in said
    finally:
        first.close()
    assert (tmp_path / "d" / LOCK_FILE).read_text().strip().isdigit()  # the holder wrote its pid
    again = hold_data_dir(tmp_path / "d")  # free once the first console is gone
    assert not isinstance(again, str)
    again.close()


def test_long_runs_refuse_an_output_they_could_not_write_before_they_start(tmp_path: Path) -> None:
    """A harvest writes results.json at its end, training its first checkpoint after an epoch, eval its JSON at the
    end: an --out that is a file, or under one, was found only then, with a traceback, and the run was lost."""
    a_file = tmp_path / "notes.txt"
    a_file.write_text("not a folder")
    result = runner.invoke(app, ["harvest", "--out", str(a_file), "--trials", "1"])
    assert result.exit_code == 2 and f"{a_file} is a file, not a folder" in _said(result.output)
    assert "trial" not in result.output.replace("--trials", "")  # refused before the first trial
    result = runner.invoke(app, ["harvest", "--out", str(a_file / "run"), "--trials", "1"])
    assert result.exit_code == 2 and "Not a directory" in _said(result.output)
    import cv2
    import numpy as np

    data = tmp_path / "set"
    (data / "images").mkdir(parents=True)
    cv2.imwrite(str(data / "images" / "a.png"), np.zeros((48, 64, 3), np.uint8))
    result = runner.invoke(app, ["detector", "train", "--data", str(data), "--out", str(tmp_path)])
    assert result.exit_code == 2 and "is a folder; give the name of a file" in _said(result.output)
    result = runner.invoke(app, ["detector", "eval", "--images", str(data / "images"), "--labels", str(data),
                                 "--json", str(a_file / "report.json")])  # fmt: skip
    assert result.exit_code == 2 and "is a file, not a folder" in _said(result.output)
    result = runner.invoke(app, ["detector", "predict", "--images", str(data / "images"), "--out", str(a_file / "b")])
    assert result.exit_code == 2 and "is a file, not a folder" in _said(result.output)
    result = runner.invoke(app, ["serve", "--data-dir", str(a_file), "--port", "8765"])
    assert result.exit_code == 2 and "--data-dir" in _said(result.output) and "token=" not in result.output


def test_serve_names_a_bad_port_or_host(tmp_path: Path) -> None:
    for port in ("-1", "70000"):
        result = runner.invoke(app, ["serve", "--port", port, "--data-dir", str(tmp_path / "d")])
        assert result.exit_code == 2 and "--port" in _said(result.output)
    result = runner.invoke(app, ["serve", "--host", "999.1.1.1", "--port", "8765", "--data-dir", str(tmp_path / "d")])
    said = _said(result.output)
    assert result.exit_code == 2 and "--host" in said and "another console" not in said, said
    assert not (tmp_path / "d").exists()


def test_an_os_error_is_one_line_and_status_2(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    """A path the options could not check ahead (say, a disk that fills) ends as bad input does, not with a
    traceback."""
    import sys

    import pytest
    import typer

    import server.cli
    from server.cli import TRACEBACK_ENV, main

    failing = typer.Typer()

    @failing.command()
    def write() -> None:
        raise OSError(28, "No space left on device", "out/results.json")

    monkeypatch.setattr(server.cli, "app", failing)
    monkeypatch.delenv(TRACEBACK_ENV, raising=False)
    monkeypatch.setattr(sys, "argv", ["detect2grasp"])
    with pytest.raises(SystemExit) as ended:
        main()
    assert ended.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("Error: [Errno 28] No space left on device: 'out/results.json'") and "Traceback" not in err


def test_port_0_is_a_free_port_printed_as_itself() -> None:
    """`serve --port 0` picks a free port before it prints the URL (it printed ":0", a URL that opens nothing)."""
    from server.cli import cannot_listen, free_port

    port = free_port("127.0.0.1")
    assert 0 < port < 65536 and cannot_listen("127.0.0.1", port) is None
    assert free_port("192.0.2.1") == 0  # a documentation address (RFC 5737), no machine's: cannot_listen then says why
