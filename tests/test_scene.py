"""The 3D scene's own joint updates put every robot frame where viser's full forward kinematics would."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import viser
from viser.extras import ViserUrdf

from robot.description import URDF_PATH
from server.scene import ConsoleScene


def test_joint_updates_match_viser_forward_kinematics() -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ConsoleScene(server)
        reference = ViserUrdf(server, URDF_PATH, root_node_name="/reference")
        names = list(reference.get_actuated_joint_names())
        rng = np.random.default_rng(0)
        for _ in range(3):  # several updates: later ones send only what moved
            q = {n: 0.006 if "finger" in n else float(rng.uniform(-0.6, 0.6)) for n in names}
            scene.update_joints(q)
            reference.update_cfg(np.array([q[n] for n in names]))
            ours, theirs = scene.urdf._joint_frames, reference._joint_frames
            assert len(ours) == len(theirs) > 6
            for a, b in zip(ours, theirs, strict=True):
                assert np.allclose(a.position, b.position, atol=1e-9)
                wa, wb = np.asarray(a.wxyz), np.asarray(b.wxyz)
                assert np.allclose(wa, wb, atol=1e-9) or np.allclose(wa, -wb, atol=1e-9)
    finally:
        server.stop()
