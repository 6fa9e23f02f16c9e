"""``detect2grasp``: the command line, composed from each floor's own sub-app, plus ``serve``."""

from __future__ import annotations

import errno
import fcntl
import os
import socket
import sys
import warnings
from pathlib import Path
from typing import IO, Annotated

import typer

from perception.cli import app as detector_app
from perception.cli import output_folder
from robot.cli import app as calibrate_app
from robot.errors import CalibrationFailed, HardwareUnavailable
from robot.hardware.cli import app as hardware_app
from server.calibrate_base import base_camera as base_camera_command
from sim.cli import app as sim_app
from sim.cli import dataset as dataset_command
from sim.cli import harvest as harvest_command

app = typer.Typer(
    help=(
        "Detect2Grasp: supervised robotic harvesting of cherry tomatoes with a base RGB-D camera and a "
        "camera between the gripper's fingers (after Koe et al., UIUC)."
    ),
    no_args_is_help=True,
    add_completion=False,
    epilog="Bad input (a missing file, an empty folder) ends with its message and exit status 2; "
    "DETECT2GRASP_TRACEBACK=1 shows the traceback.",
)
# `detector dataset` renders from the simulator, so it is attached here, on the floor that sees both.
detector_app.command("dataset")(dataset_command)
app.add_typer(
    detector_app, name="detector", help="The berry detector: synthetic data, training, prediction, evaluation."
)
calibrate_app.command("base-camera", short_help="The base camera's pose from a red ball between the fingers.")(
    base_camera_command
)  # builds a backend by name, as `serve` does
app.add_typer(
    calibrate_app, name="calibrate", help="Robot calibrations: the approach-angle workspace analysis, the base camera."
)
app.add_typer(
    sim_app, name="sim", help="The simulated world: list scenes and scenarios, write snapshots of both cameras."
)
app.command("harvest")(harvest_command)
app.add_typer(hardware_app, name="hardware", help="The real robot: check its devices before the console drives them.")


@app.command()
def serve(
    backend: Annotated[
        str,
        typer.Option(
            help="Robot backend: sim (pybullet in a process of its own), sim-inprocess (in this one), or hardware "
            "(the real Lite 6, RealSense and tip camera named in --hardware-config; not yet run on a real robot)."
        ),
    ] = "sim",
    scenario: Annotated[
        str | None,
        typer.Option(
            "--scenario",
            "--scene",
            help="Simulated scene to load (default base); with --backend hardware, the label its trials are filed "
            "under in the Table I summary (default real).",
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the simulated world.")] = 1,
    host: Annotated[
        str,
        typer.Option(
            help="Address to listen on; keep 127.0.0.1 unless others must reach it (0.0.0.0: every interface, and "
            "a URL is printed for each of this machine's addresses)."
        ),
    ] = "127.0.0.1",
    port: Annotated[
        int,
        typer.Option(
            min=0, max=65535, help="The one port for the page, the API and the 3D scene (0: a free one, printed)."
        ),
    ] = 8000,
    data_dir: Annotated[
        Path, typer.Option(help="Where the console keeps its trial store, keyframes and token.")
    ] = Path("data"),
    token: Annotated[
        str | None, typer.Option(help="Access token (default: a random one, kept in DATA_DIR/token).")
    ] = None,
    retreat: Annotated[
        bool,
        typer.Option(
            help="After each trial (but one STOP halted), back the arm out of the plant along its line of sight and "
            "return it to the pose it scanned from (--no-retreat: leave it where the trial ended; POST /api/retreat "
            "does it on request)."
        ),
    ] = True,
    weights: Annotated[
        Path | None,
        typer.Option(
            help="BerryNet weights for both cameras (default: the shipped perception/weights/berrynet.pt; the "
            "model card lists the others)."
        ),
    ] = None,
    hardware_config: Annotated[
        Path | None,
        typer.Option(
            help="With --backend hardware: the TOML file of the robot's devices (robot/hardware/backend.py; "
            "check them first with `detect2grasp hardware check --config FILE`)."
        ),
    ] = None,
    base_calibration: Annotated[
        Path | None,
        typer.Option(
            help="The base camera's calibration from `detect2grasp calibrate base-camera` or the console's "
            "Calibrate camera, made on this robot or in the simulator on this seed, applied to every base-camera "
            "frame. Without it the console starts with DATA_DIR/base_camera.json (what the page's Calibrate camera "
            "writes) if that file says it was made on this robot (the same scene and seed, or the same "
            "--hardware-config file), and says at start whether it did."
        ),
    ] = None,
    cloud_voxel_mm: Annotated[
        float,
        typer.Option(
            min=0.0,
            help="The 3D view draws the scan's point cloud with one point in each cube of this side, in mm; 0: "
            "every point (three times as many for a scan's six views of seed 1's row, each frame of the 3D view "
            "about twice the work on a weak GPU).",
        ),
    ] = 5.0,
    saved_calibration: Annotated[
        bool,
        typer.Option(
            "--saved-calibration/--no-saved-calibration",
            help="--no-saved-calibration: start with the pose the robot computes even when DATA_DIR holds a "
            "calibration made on this robot.",
        ),
    ] = True,
) -> None:
    """Start the operator console (web page, REST API and live 3D scene) on one port."""
    from server.app import serve as make_server
    from server.session import BACKENDS
    from server.settings import Settings
    from sim.config import SCENES

    if backend not in BACKENDS:
        raise typer.BadParameter(f"unknown backend {backend!r}; available: {', '.join(sorted(BACKENDS))}")
    if backend == "hardware":
        if hardware_config is None:
            raise typer.BadParameter("the hardware backend needs its devices' file", param_hint="--hardware-config")
        from robot.hardware.backend import load_hardware_config

        try:
            load_hardware_config(hardware_config)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--hardware-config") from None
        scenario = scenario or "real"
    elif scenario is None:
        scenario = "base"
    elif scenario not in SCENES:
        raise typer.BadParameter(f"unknown scene {scenario!r}; choose one of: {', '.join(SCENES)}")
    if weights is not None and not weights.is_file():
        raise typer.BadParameter(f"no weights file at {weights}", param_hint="--weights")
    from dataclasses import replace

    from server.auth import load_or_create_token
    from server.calibrate_base import choose_base_calibration

    settings = Settings(
        backend=backend,
        scene=scenario,
        seed=seed,
        host=host,
        port=port,
        data_dir=data_dir,
        retreat_after_trial=retreat,
        weights=weights,
        hardware_config=hardware_config,
        base_calibration=base_calibration,
        saved_base_calibration=saved_calibration,
        cloud_voxel_m=cloud_voxel_mm / 1000.0 if cloud_voxel_mm > 0 else None,
    )
    try:  # the console decides the same way when it starts; this says what it will do, or ends on a bad file
        _, calibration_note = choose_base_calibration(settings, saved_calibration)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--base-calibration") from None
    if port == 0:  # a free port of the system's choosing, so that the URL printed below is the real one
        port = free_port(host)
        settings = replace(settings, port=port)
    # Before the robot starts (seconds) and before a URL to another server is printed:
    refused = cannot_listen(host, port)
    if refused is not None:
        why, in_use = refused
        raise typer.BadParameter(
            f"cannot listen on {host}:{port}: {why}"
            + (" (another console running?); stop it or pick another --port" if in_use else "; check --host"),
            param_hint="--port" if in_use else "--host",
        )
    output_folder(data_dir, "--data-dir")
    holder = hold_data_dir(data_dir)  # kept for the process's life: one console per data directory
    if isinstance(holder, str):
        raise typer.BadParameter(holder, param_hint="--data-dir")
    token = load_or_create_token(data_dir, token)
    settings = replace(settings, token=token)
    if calibration_note is not None:
        typer.echo(f"base camera: {calibration_note}")
    typer.echo(f"Detect2Grasp console (backend {backend}, scene {scenario}, seed {seed}), open:")
    for url in console_urls(host, port, token):
        typer.echo(f"    {url}")
    # The simulation, the tip publisher and the scene thread keep the GIL busy; handing it over every 1 ms
    # rather than every 5 ms keeps request latency low (bench/console.py measures it).
    sys.setswitchinterval(0.001)
    server = make_server(settings)
    try:
        server.run()  # live tip views are told to end at shutdown; anything else open gets 3 s
    except SystemExit:  # uvicorn exits (status 3) when the app does not start
        error = getattr(server.console_app.state, "startup_error", None)
        if error is not None:  # uvicorn has logged the traceback; the last line says what failed
            raise ValueError(f"the console did not start: {error}") from None
        raise


WILDCARD_HOSTS = ("0.0.0.0", "::", "")


LOCK_FILE = "console.lock"


def hold_data_dir(data_dir: Path) -> IO[str] | str:
    """Lock ``data_dir`` for this console (``DATA_DIR/console.lock``, holding its pid) and return the open file,
    which keeps the lock until the process ends; or why not. Two consoles on one directory would share its token
    and calibration files, and each would end the other's running trial as left over from a stopped console."""
    data_dir.mkdir(parents=True, exist_ok=True)
    f = (data_dir / LOCK_FILE).open("a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        pid = f.read().strip() or "unknown"
        f.close()
        return f"{data_dir} is in use by another console (pid {pid}); stop it or pick another --data-dir"
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def free_port(host: str) -> int:
    """A port nothing listens on at ``host`` now (0 where ``host`` cannot be bound: ``cannot_listen`` says why)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, 0))
        except OSError:
            return 0
        return int(probe.getsockname()[1])


def cannot_listen(host: str, port: int) -> tuple[str, bool] | None:
    """Why ``host``:``port`` cannot be listened on (the system's words) and whether it is because the port is taken
    (else the address: a name that does not resolve, an address of another machine), or None when it can. Bound the
    way uvicorn binds (address reuse on), so a port left in TIME_WAIT by a console just stopped counts as free."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as exc:
            return exc.strerror or str(exc), exc.errno in (errno.EADDRINUSE, errno.EACCES)
    return None


def console_urls(host: str, port: int, token: str) -> list[str]:
    """The URLs to open the console at. Listening on every interface (``--host 0.0.0.0``, so a tablet on the tunnel's
    wifi can reach it), that is this machine's own address and then each of its network addresses, since a browser
    cannot open 0.0.0.0 from another machine."""
    if host not in WILDCARD_HOSTS:
        return [f"http://{'[' + host + ']' if ':' in host else host}:{port}/?token={token}"]
    return [f"http://{address}:{port}/?token={token}" for address in ["127.0.0.1", *_network_addresses()]]


def _network_addresses() -> list[str]:
    """This machine's IPv4 addresses other than loopback: its host name's, and the one its default route leaves by
    (a UDP socket's connect picks it and sends nothing)."""
    import socket
    from contextlib import suppress

    found: list[str] = []
    with suppress(OSError):
        found += [str(info[4][0]) for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)]
    with suppress(OSError), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("10.254.254.254", 1))
        found.append(str(s.getsockname()[0]))
    return list(dict.fromkeys(a for a in found if not a.startswith("127.") and a != "0.0.0.0"))


export_app = typer.Typer(help="Export what the console recorded.", no_args_is_help=True)
app.add_typer(export_app, name="export", help="Export the console's recordings (tip-camera keyframes as YOLO data).")


@export_app.command("dataset")
def export_dataset(
    out: Annotated[Path, typer.Option(help="Folder for the YOLO dataset (images/, labels/, classes.txt).")],
    data_dir: Annotated[Path, typer.Option(help="The console's data directory.")] = Path("data"),
    outcome: Annotated[
        str,
        typer.Option(
            help="Whose frames: all, succeeded or failed (aborted included), by each trial's outcome, the operator's "
            "verdict where there is one. The failed trials' frames are where corrections help most."
        ),
    ] = "all",
) -> None:
    """Write the trials' tip-camera keyframes with the detector's boxes as a YOLO dataset, to correct and
    fine-tune on (`detect2grasp detector train --data OUT --init perception/weights/berrynet.pt`); OUT/manifest.csv
    gives each image's trial, berry, time, outcome and failure cause."""
    from server.export import OUTCOMES, export_yolo

    if outcome not in OUTCOMES:
        raise typer.BadParameter(f"unknown outcome {outcome!r}; use one of: {', '.join(OUTCOMES)}")
    n_images, n_boxes = export_yolo(data_dir, out, outcome)
    typer.echo(f"wrote {n_images} images with {n_boxes} boxes to {out} (trials: {outcome}; see {out / 'manifest.csv'})")


TRACEBACK_ENV = "DETECT2GRASP_TRACEBACK"


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: object = None,
    line: object = None,
) -> None:
    print(f"Warning: {message}", file=sys.stderr)


def main() -> None:
    """Run the command line; bad input (a missing file, an empty folder, an output path that is a file, a checkpoint
    that does not fit, a device of the robot that does not open) ends with its message and exit status 2 instead
    of a traceback, unless DETECT2GRASP_TRACEBACK=1; a warning (say, some images without a label file) is one line,
    "Warning: ...", without the line of code that raised it."""
    if os.environ.get(TRACEBACK_ENV) != "1":
        warnings.showwarning = _show_warning
    try:
        app()
    # OSError: what the options could not check ahead, such as a disk that fills, said in the system's words
    except (OSError, ValueError, HardwareUnavailable, CalibrationFailed) as e:
        if os.environ.get(TRACEBACK_ENV) == "1":
            raise
        print(f"Error: {e}", file=sys.stderr)
        print(f"(set {TRACEBACK_ENV}=1 to see where it was raised)", file=sys.stderr)
        raise SystemExit(2) from None
