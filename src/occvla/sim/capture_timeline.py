"""When each sensor of the rig captures, as nuScenes v1.0 records it: per channel one time-ordered
chain (sample_data prev / next) of key-frame captures and the sweeps between them, each capture
with its own ego pose, interpolated along the ego path.

nuScenes runs the cameras at 12 Hz and LIDAR_TOP at 20 Hz; a sample (key frame, 2 Hz) takes the
lidar sweep at its timestamp and, per camera, the image taken when the spinning lidar passed that
camera's optical axis, so a key-frame image is up to one lidar revolution (50 ms) later than the
sample. Between two key frames a camera has 5 sweeps and the lidar 9 (`is_key_frame: false`, files
under `sweeps/<CHANNEL>/`); like the devkit's `get_boxes`, which interpolates a sweep's boxes
between its sample and that sample's prev, a sweep belongs to the *next* key frame.

The sweeps' files are not written: nothing reads them (the devkit never opens a file on load, and
prepare uses key frames only), and rendering 5 camera and 9 lidar sweeps per key frame would make
`occvla synth` several times slower. Key-frame images are rendered at the sample's (lidar) pose;
their own ego pose is at most 50 ms along the path from it.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

from occvla.core.geometry import wrap_angle
from occvla.sim import nuscenes_tables as nt
from occvla.sim.rig import LIDAR_NAME, camera_yaw_deg, yaw_quaternion

CAMERA_HZ = 12
LIDAR_HZ = 20
LIDAR_REVOLUTION_US = 1_000_000 // LIDAR_HZ


@dataclass(frozen=True)
class Capture:
    channel: str
    frame: int  # the key frame this capture is, or follows (a sweep)
    sweep: int  # 0: the key frame's own capture; 1.. the sweeps after it
    timestamp_us: int

    @property
    def is_key_frame(self) -> bool:
        return self.sweep == 0


def sweeps_per_interval(channel: str) -> int:
    """Captures strictly between two key frames: 5 for a camera, 9 for the lidar."""
    hz = LIDAR_HZ if channel == LIDAR_NAME else CAMERA_HZ
    return round(nt.FRAME_US * hz / 1_000_000) - 1


def key_offset_us(channel: str) -> int:
    """How long after the sample a channel's key-frame capture is: the lidar turns clockwise from
    the front (a camera at yaw -55 deg fires 55/360 of a revolution after the sample)."""
    if channel == LIDAR_NAME:
        return 0
    return round(((-camera_yaw_deg(channel)) % 360.0) / 360.0 * LIDAR_REVOLUTION_US)


def channel_captures(channel: str, scene_index: int, num_frames: int) -> list[Capture]:
    """Every capture of one channel in one scene, in time order (the prev / next chain)."""
    offset = key_offset_us(channel)
    n_sweeps = sweeps_per_interval(channel)
    period = nt.FRAME_US / (n_sweeps + 1)
    captures = []
    for f in range(num_frames):
        key = nt.frame_timestamp(scene_index, f) + offset
        captures.append(Capture(channel, f, 0, key))
        if f + 1 < num_frames:
            captures += [Capture(channel, f, k, key + round(k * period)) for k in range(1, n_sweeps + 1)]
    return captures


def capture_filename(scene_name: str, capture: Capture, extension: str) -> str:
    folder = "samples" if capture.is_key_frame else "sweeps"
    ch = capture.channel
    return f"{folder}/{ch}/{scene_name}__{ch}__{capture.timestamp_us}.{extension}"


def pose_at(key_poses: list[tuple[float, float, float]], key_times_us: list[int], t_us: int) -> tuple[float, float, float]:
    """(x, y, yaw) at t: linear between the surrounding key frames (yaw the short way round),
    extrapolated from the last interval past the last key frame."""
    if len(key_poses) == 1:
        return key_poses[0]
    i = min(max(bisect.bisect_right(key_times_us, t_us) - 1, 0), len(key_poses) - 2)
    a = (t_us - key_times_us[i]) / (key_times_us[i + 1] - key_times_us[i])
    if a in (0.0, 1.0):  # a key frame's own pose, bit for bit
        return key_poses[i + int(a)]
    (x0, y0, yaw0), (x1, y1, yaw1) = key_poses[i], key_poses[i + 1]
    return x0 + a * (x1 - x0), y0 + a * (y1 - y0), wrap_angle(yaw0 + a * wrap_angle(yaw1 - yaw0))


@dataclass(frozen=True)
class ChannelFormat:
    fileformat: str  # sample_data.fileformat: "jpg" / "pcd"
    extension: str  # of the file name: "jpg" / "pcd.bin"
    width: int  # 0 for the lidar
    height: int


@dataclass(frozen=True)
class CaptureRecords:
    capture: Capture
    sample_data: dict
    ego_pose: dict


def scene_capture_records(seed: int, tok, scene_index: int, scene_name: str,
                          key_poses: list[tuple[float, float, float]], sample_tokens: list[str],
                          formats: dict[str, ChannelFormat]) -> list[CaptureRecords]:
    """sample_data and ego_pose records of every capture of a scene, channel by channel.

    `tok(*parts)` makes the scene's tokens; a key frame's sample_data token is
    tok("sample_data", channel, frame), a sweep's tok("sample_data", channel, frame, sweep)."""
    n = len(key_poses)
    key_times = [nt.frame_timestamp(scene_index, f) for f in range(n)]
    out = []
    for channel, fmt in formats.items():
        captures = channel_captures(channel, scene_index, n)
        tokens = [tok("sample_data", c.channel, c.frame) if c.is_key_frame else
                  tok("sample_data", c.channel, c.frame, c.sweep) for c in captures]
        for i, c in enumerate(captures):
            x, y, yaw = pose_at(key_poses, key_times, c.timestamp_us)
            pose_token = tok("ego_pose", c.channel, c.frame, c.sweep)
            pose = {"token": pose_token, "timestamp": c.timestamp_us,
                    "rotation": [nt.table_float(v) for v in yaw_quaternion(yaw)],
                    "translation": [nt.table_float(x), nt.table_float(y), 0.0]}
            data = {"token": tokens[i], "sample_token": sample_tokens[c.frame if c.is_key_frame else c.frame + 1],
                    "ego_pose_token": pose_token, "calibrated_sensor_token": nt.calibrated_sensor_token(seed, channel),
                    "timestamp": c.timestamp_us, "fileformat": fmt.fileformat, "is_key_frame": c.is_key_frame,
                    "height": fmt.height, "width": fmt.width,
                    "filename": capture_filename(scene_name, c, fmt.extension),
                    "prev": tokens[i - 1] if i > 0 else "", "next": tokens[i + 1] if i + 1 < len(captures) else ""}
            out.append(CaptureRecords(c, data, pose))
    return out
