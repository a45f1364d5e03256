#!/usr/bin/env python3
"""Writes the committed seed corpora of the fuzz targets into fuzz/seeds/<target>/.

Run with the project's venv (pymavlink, OpenCV): `.venv/bin/python fuzz/make_seeds.py`. Seeds are
small valid (and a few nearly valid) inputs of each format, so libFuzzer starts from inputs that
reach deep into the parsers; the byte layouts the targets expect are in their doc comments.
"""

import os
import struct
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
import cv2  # noqa: E402
import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SEEDS = HERE / "seeds"


def put(target: str, name: str, data: bytes) -> None:
    d = SEEDS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def y4m(w: int, h: int, cs: str, frames: list[tuple[str, int]], fps: str = "24:1") -> bytes:
    out = bytearray(f"YUV4MPEG2 W{w} H{h} F{fps} Ip A1:1 C{cs}\n".encode())
    chroma = 0 if cs == "mono" else 2 * ((w + 1) // 2) * ((h + 1) // 2)
    for params, k in frames:
        out += (b"FRAME " + params.encode() + b"\n") if params else b"FRAME\n"
        out += bytes((i * 7 + k * 13) % 256 for i in range(w * h))
        out += bytes([128]) * chroma
    return bytes(out)


def seeds_y4m() -> None:
    put("y4m_source", "mono_3.y4m", y4m(16, 12, "mono", [("", 0), ("", 1), ("", 2)]))
    put("y4m_source", "420jpeg_2.y4m", y4m(6, 4, "420jpeg", [("", 0), ("", 1)], fps="30000:1001"))
    put("y4m_source", "recorder_params.y4m",
        y4m(4, 2, "mono", [("Xt=0.0123 Xi=3", 0), ("Xt=0.0871 Xi=4 Xr=0.05 Xp=-0.125", 1), ("Xi=20", 2)]))
    full = y4m(8, 6, "mono", [("", 0), ("", 1)])
    put("y4m_source", "truncated.y4m", full[:-5])
    put("y4m_source", "bad_params.y4m", y4m(4, 2, "mono", [("Xt=0.1", 0), ("Xt=0.05", 1)]))
    put("y4m_source", "444.y4m", y4m(4, 4, "444", [("", 0)]))
    # The first two frames of the replay clip (96x72 mono).
    clip = (REPO / "tests/fixtures/replay_clip.y4m").read_bytes()
    nl = clip.index(b"\n") + 1
    put("y4m_source", "replay_clip_2.y4m", clip[: nl + 2 * (6 + 96 * 72)])


def seeds_images() -> None:
    img = (np.arange(8 * 6, dtype=np.uint8).reshape(6, 8) * 5).astype(np.uint8)
    ok, png = cv2.imencode(".png", img)
    ok2, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    ok3, cpng = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    assert ok and ok2 and ok3
    sep = b"\xff\x00\xff\x00"
    put("image_dir_source", "one_png", bytes([0]) + png.tobytes())
    put("image_dir_source", "one_jpg", bytes([3]) + jpg.tobytes())  # 1 file, kinds bit0 = 1: .jpg
    put("image_dir_source", "png_jpg", bytes([1 + 3 * 2]) + png.tobytes() + sep + jpg.tobytes())
    put("image_dir_source", "three", bytes([2]) + png.tobytes() + sep + cpng.tobytes() + sep + png.tobytes()[:40])


def seeds_convert() -> None:
    cam = REPO / "tests/fixtures/camera"
    # [format (0 GREY, 1 YUYV, 2 MJPG), width - 1, height - 1, stride code, split] + buffer
    grey = (cam / "grey_64x48_stride72.raw").read_bytes()
    put("camera_convert", "grey_stride72", bytes([0, 63, 47, 128 + 8, 200]) + grey)
    put("camera_convert", "grey_small", bytes([0, 3, 2, 0, 5]) + bytes(range(12)))
    yuyv = (cam / "yuyv_64x48.raw").read_bytes()
    put("camera_convert", "yuyv_64x48", bytes([1, 63, 47, 0, 100]) + yuyv)
    put("camera_convert", "yuyv_small", bytes([1, 1, 1, 0, 3]) + bytes([10, 128, 20, 128, 30, 0, 40, 255]))
    for name in ["mjpeg_64x48.jpg", "mjpeg_64x48_nodht.jpg", "mjpeg_64x48_truncated.jpg", "mjpeg_64x48_badheader.jpg"]:
        put("camera_convert", name.replace(".jpg", ""), bytes([2, 63, 47, 0, 255]) + (cam / name).read_bytes())


def seeds_config() -> None:
    text = (REPO / "config/follower.toml").read_text()
    put("config_parse", "follower.toml", text.encode())
    put("config_parse", "empty.toml", b"")
    put("config_parse", "small.toml", b"[inference]\ninput_width = 192\ninput_height = 144\ncpu_affinity = [4]\n"
        b"[failsafe]\nframe_timeout_periods = 3.0\nlost_leader_action = \"land\"\n"
        b"[source]\nuri = \"y4m:-\"\nread_timeout_s = 0.5\n[link]\naddress = \"udpout:127.0.0.1:14540\"\n")
    put("config_parse", "bad.toml", b"[camera]\nhfov_deg = nan\n[track]\nmin_range_m = 5.0\nmax_range_m = 2.0\n")
    # Timeouts that are finite but do not fit a Duration (issue 7: they panicked downstream).
    put("config_parse", "huge_timeouts.toml", b"[source]\nread_timeout_s = 1e300\n[failsafe]\nframe_timeout_periods = 1e300\n"
        b"autopilot_timeout_s = 1e300\n")
    put("config_parse", "huge_failsafe.toml", b"[failsafe]\nframe_timeout_periods = 1e300\n")
    # measure.hysteresis_threshold at its limit, a lowered threshold (issue 13).
    put("config_parse", "hysteresis_threshold.toml", b"[measure]\nthreshold = 0.6\nhysteresis_threshold = 0.6\n")


class _Buf:
    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, b: bytes) -> None:
        self.data += b


def _link(sysid: int = 7, comp: int = 1, key: bytes | None = None) -> tuple[mav.MAVLink, _Buf]:
    buf = _Buf()
    m = mav.MAVLink(buf, srcSystem=sysid, srcComponent=comp)
    if key is not None:
        m.signing.secret_key = key
        m.signing.sign_outgoing = True
        m.signing.link_id = 0
        m.signing.timestamp = 1
    return m, buf


def _traffic(m: mav.MAVLink) -> list[bytes]:
    px4_offboard = 6 << 16
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED
    msgs = [
        m.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, px4_offboard, mav.MAV_STATE_ACTIVE),
        m.attitude_encode(1000, 0.05, -0.1, 0.3, 0.0, 0.0, 0.0),
        m.command_ack_encode(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_ACCEPTED),
        m.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, 4, mav.MAV_STATE_ACTIVE),
        m.statustext_encode(mav.MAV_SEVERITY_INFO, b"hello"),
    ]
    return [x.pack(m) for x in msgs]


def seeds_mavlink() -> None:
    # First byte: bit 0 serial stream, bit 1 signing (key 0x5A * 32), bit 2 autopilot id 7 only.
    m, _ = _link()
    frames = _traffic(m)
    put("mavlink_receive", "udp_plain", bytes([0]) + b"\n--\n".join(frames))
    put("mavlink_receive", "udp_fixed_id", bytes([4]) + b"\n--\n".join(frames))
    put("mavlink_receive", "serial_plain", bytes([1, len(frames[0]) + 3]) + b"".join(frames))
    other, _ = _link(sysid=9)
    put("mavlink_receive", "serial_two_systems", bytes([5, 10]) + b"".join(_traffic(other) + frames))
    ms, _ = _link(key=bytes([0x5A]) * 32)
    sframes = _traffic(ms)
    put("mavlink_receive", "udp_signed", bytes([2]) + b"\n--\n".join(sframes))
    put("mavlink_receive", "serial_signed", bytes([3, 30]) + b"".join(sframes))
    garbage = bytes([0xFD, 255, 0, 0, 0, 1, 1, 0, 0, 0]) + struct.pack("<I", 0xDEADBEEF)
    put("mavlink_receive", "udp_garbage_then_heartbeat", bytes([0]) + garbage + b"\n--\n" + frames[0])
    # MAVLink 1 heartbeat.
    m1, _ = _link()
    os.environ["MAVLINK20"] = ""
    from pymavlink.dialects.v10 import common as mav1
    buf = _Buf()
    l1 = mav1.MAVLink(buf, srcSystem=7, srcComponent=1)
    hb1 = l1.heartbeat_encode(mav1.MAV_TYPE_QUADROTOR, mav1.MAV_AUTOPILOT_PX4, 129, 6 << 16, 4).pack(l1)
    put("mavlink_receive", "udp_v1", bytes([0]) + hb1)


if __name__ == "__main__":
    seeds_y4m()
    seeds_images()
    seeds_convert()
    seeds_config()
    seeds_mavlink()
    for d in sorted(SEEDS.iterdir()):
        files = list(d.iterdir())
        print(f"{d.name}: {len(files)} seeds, {sum(f.stat().st_size for f in files)} bytes")
