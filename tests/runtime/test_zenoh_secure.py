"""The secure Zenoh deployment of configs/zenoh/ on loopback: TLS with mutual authentication,
user/password, the access-control list, and frame authentication inside it.

Certificates and secrets are made in the test (scripts/zenoh_secure_setup.sh, openssl); the
shipped example settings files are loaded as they are, only the port is changed.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import zenoh

from cade.runtime import zenoh_io as z

pytestmark = [pytest.mark.timeout(120),
              pytest.mark.skipif(shutil.which("openssl") is None,
                                 reason="openssl is needed to make the test certificates")]

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "configs" / "zenoh"
CONNECT_S = 10.0
REFUSED_WAIT_S = 2.5
"""How long a refused node is given to (not) connect."""


@dataclass
class Deployment:
    dir: Path
    runtime: z.ZenohSettings
    camera: z.ZenohSettings
    monitor: z.ZenohSettings
    endpoint: str


def _setup(dest: Path) -> None:
    for f in EXAMPLE.glob("*.json"):
        shutil.copy(f, dest / f.name)
    subprocess.run([str(ROOT / "scripts" / "zenoh_secure_setup.sh"), str(dest), "1"],
                   check=True, capture_output=True, timeout=60)


@pytest.fixture()
def deployment(tmp_path: Path) -> Deployment:
    _setup(tmp_path)
    ep = f"tls/127.0.0.1:{z.free_tcp_port()}"
    load = z.ZenohSettings.from_file
    return Deployment(tmp_path,
                      load(tmp_path / "runtime.json").with_overrides(listen=(ep,)),
                      load(tmp_path / "camera.json").with_overrides(connect=(ep,)),
                      load(tmp_path / "monitor.json").with_overrides(connect=(ep,)),
                      ep)


def _image(seed: int = 0) -> np.ndarray:
    return np.full((48, 64, 3), 30 + seed, np.uint8)


def _peers(s: zenoh.Session) -> int:
    return len(list(s.info.peers_zid())) + len(list(s.info.routers_zid()))


def _drain(sub) -> list[bytes]:
    out = []
    while (s := sub.try_recv()) is not None:
        out.append(s.payload.to_bytes())
    return out


def test_example_settings_resolve_relative_to_their_file(deployment: Deployment) -> None:
    r = deployment.runtime
    assert r.tls and Path(r.tls_root_ca).is_file()  # type: ignore[arg-type]
    assert Path(r.frame_key_file) == deployment.dir / "secrets" / "frame.key"  # type: ignore
    assert r.access_control is not None and r.access_control["default_permission"] == "deny"
    assert deployment.camera.frame_key() == r.frame_key()
    assert deployment.monitor.frame_key_file is None


def test_secured_feed_accepts_the_camera_and_refuses_and_counts_forgeries(
        deployment: Deployment) -> None:
    d = deployment
    rt = z.open_session(d.runtime)
    sessions = [rt]
    try:
        src = z.ZenohFrameSource(rt, d.runtime)
        out = z.DecisionPublisher(rt, d.runtime)
        cam_s = z.open_session(d.camera)
        mon_s = z.open_session(d.monitor)
        sessions += [cam_s, mon_s]
        assert z.wait_connected(cam_s, CONNECT_S) and z.wait_connected(mon_s, CONNECT_S)
        cam = z.CameraPublisher(cam_s, d.camera)
        assert cam.signed
        decisions = mon_s.declare_subscriber(z.decision_key("uav0"),
                                             zenoh.handlers.FifoChannel(64))
        # the camera's signed frames reach the runtime
        deadline = time.monotonic() + CONNECT_S
        f = None
        while f is None and time.monotonic() < deadline:
            cam.publish(_image())
            f = src.wait_frame(0.05)
        assert f is not None and f.meta["authenticated"] and src.info()["tls"]
        # the runtime's outputs reach the monitor (decisions, liveliness)
        deadline = time.monotonic() + CONNECT_S
        got: list[bytes] = []
        while not got and time.monotonic() < deadline:
            out.publish_decision({"frame": 1})
            time.sleep(0.05)
            got = _drain(decisions)
        assert got and json.loads(got[0]) == {"frame": 1}
        assert z.live_runtimes(mon_s) == ["uav0"]
        # the ACL: the camera may not put decisions, the monitor may not put frames
        received = src.counters.received
        cam_s.put(z.decision_key("uav0"), b'{"forged": "by the camera"}')
        mon_s.put(src.key, b"\xff\xd8\xff forged frame", attachment=b"\x01" * 28)
        payload, head = z.encode_image(_image(), "jpeg")
        mon_s.put(src.key, payload, attachment=head.to_bytes())
        time.sleep(1.0)
        assert src.counters.received == received  # refused by the runtime's ACL on arrival
        assert all(b"forged" not in m for m in _drain(decisions))
        # inside the secured feed, frame authentication: a camera-role node without the frame
        # key (an old or stolen camera configuration), and a replay of a recorded signed frame
        unsigned = z.CameraPublisher(cam_s, replace(d.camera, frame_key_file=None))
        c = src.counters
        key = d.camera.frame_key()
        assert key is not None
        head_b = head.to_bytes()
        signed_att = head_b + z.frame_tag(key, src.key, head_b, payload)
        cam_s.put(src.key, payload, attachment=signed_att)  # first time: accepted
        _wait(lambda: c.received >= received + 1)
        for _ in range(3):
            unsigned.publish(_image())
            cam_s.put(src.key, payload, attachment=signed_att)  # the same frame again
        _wait(lambda: c.dropped_forged >= 3 and c.dropped_replayed >= 3, str(c))
        assert c.dropped_forged == 3 and c.dropped_replayed == 3
        info = src.info()
        assert info["dropped_forged"] == 3 and info["dropped_replayed"] == 3
        # the real camera goes on (the accepted manual frame is taken first)
        assert src.latest() is not None
        seq = cam.publish(_image(1))
        g = src.wait_frame(CONNECT_S)
        assert g is not None and g.id == seq
        decisions.undeclare()
        unsigned.close()
        cam.close()
        out.close()
        src.close()
    finally:
        for s in reversed(sessions):
            s.close()


def _wait(cond, what: str = "", timeout_s: float = CONNECT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def test_nodes_without_the_right_certificate_or_password_cannot_connect(
        deployment: Deployment, tmp_path: Path) -> None:
    d = deployment
    other = tmp_path / "other-ca"
    subprocess.run([str(ROOT / "scripts" / "zenoh_pki.sh"), str(other), "1", "camera"],
                   check=True, capture_output=True, timeout=60)
    wrong = tmp_path / "wrong.password"
    wrong.write_text("not-the-password\n")
    cam = d.camera
    intruders = {
        "certificate of another CA (CN camera)": cam.with_overrides(
            tls_root_ca=str(other / "ca.pem"), tls_certificate=str(other / "camera.pem"),
            tls_private_key=str(other / "camera.key")),
        "wrong password": cam.with_overrides(password_file=str(wrong)),
        "unknown user": cam.with_overrides(user="intruder"),
        "no user/password": z.ZenohSettings(listen=(), connect=cam.connect,
                                            tls_root_ca=cam.tls_root_ca,
                                            tls_certificate=cam.tls_certificate,
                                            tls_private_key=cam.tls_private_key),
        "plain TCP to the TLS port": z.ZenohSettings(
            listen=(), connect=(d.endpoint.replace("tls/", "tcp/"),), user=cam.user,
            password_file=cam.password_file),
    }
    with z.open_session(d.runtime) as rt:
        opened = {name: z.open_session(s) for name, s in intruders.items()}
        try:
            time.sleep(REFUSED_WAIT_S)
            connected = [name for name, s in opened.items() if _peers(s)]
            assert connected == [] and _peers(rt) == 0
            with z.open_session(cam) as ok:  # the real camera, for contrast
                assert z.wait_connected(ok, CONNECT_S)
        finally:
            for s in opened.values():
                s.close()


def test_certificate_and_user_name_must_both_match_a_subject(deployment: Deployment) -> None:
    """The monitor's certificate with the camera's (stolen) password connects, but matches no
    ACL subject (camera needs CN camera *and* user camera): nothing it puts is accepted."""
    d = deployment
    mixed = d.monitor.with_overrides(user="camera", password_file=d.camera.password_file,
                                     frame_key_file=d.camera.frame_key_file)
    with z.open_session(d.runtime) as rt, z.open_session(mixed) as ms:
        src = z.ZenohFrameSource(rt, d.runtime)
        assert z.wait_connected(ms, CONNECT_S)
        pub = z.CameraPublisher(ms, mixed)
        for _ in range(10):
            pub.publish(_image())
            time.sleep(0.05)
        assert src.counters.received == 0 and src.latest() is None
        pub.close()
        src.close()


@pytest.mark.parametrize("kwargs,message", [
    (dict(tls_root_ca="ca.pem"), "TLS needs all of"),
    (dict(tls_root_ca="a", tls_certificate="b", tls_private_key="c",
          listen=("tcp/127.0.0.1:7447",)), "every endpoint must be tls/"),
    (dict(user="camera"), "needs both user and password_file"),
    (dict(credentials_file="c.txt"), "credentials_file needs"),
    (dict(access_control=["x"]), "access_control must be an object"),
    (dict(max_payload_bytes=0), "max_payload_bytes"),
    (dict(frame_max_age_s=float("nan")), "frame_max_age_s"),
])
def test_security_settings_are_validated(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        z.ZenohSettings(**kwargs)


def test_missing_security_files_are_a_one_line_error(tmp_path: Path) -> None:
    s = z.ZenohSettings(listen=(f"tls/127.0.0.1:{z.free_tcp_port()}",),
                        tls_root_ca=str(tmp_path / "ca.pem"),
                        tls_certificate=str(tmp_path / "n.pem"),
                        tls_private_key=str(tmp_path / "n.key"))
    with pytest.raises(ValueError, match=r"tls_root_ca .*ca\.pem' does not exist") as e:
        z.open_session(s)
    assert "\n" not in str(e.value)
