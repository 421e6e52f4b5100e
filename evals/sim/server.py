#!/usr/bin/env python3
"""The MuJoCo ALOHA simulator, driven by act-eval over stdin/stdout.

Physics and rewards are gym-aloha's (0.1.5, with mujoco 3.8.1 and dm-control 1.0.41): its task
classes, XML assets and pose samplers, stepped through dm_control at DT = 0.02 s. What differs is
what gets rendered: only the cameras a request names, at the size it names, and nothing otherwise
(gym-aloha renders three 480x640 cameras every step and returns one).

Protocol. Every message either way is a frame: u32 little-endian N, then N bytes holding u32 LE H,
an H-byte UTF-8 JSON header, and a body. The header's "tensors" lists [{"name", "dtype", "shape"}]
("f64" little-endian or "u8"), laid out back to back in the body in that order.

Requests ("cmd"):
  reset    {"task": "transfer_cube"|"insertion", "seed": int, "mode": "joint"|"ee",
            "cameras": ["top", ...], "height": int, "width": int, "quality": "stock"|"fast"|"fastest"}
  step     tensor "action": f64[14] (joint mode) or f64[16] (ee mode: xyz, quat wxyz, gripper per arm)
  render   {"cameras": [...], "height", "width"}: images of the current state, no step
  close
Replies: {"ok": true, "reward": r, "step": t, "tensors": qpos f64[14], qvel f64[14],
env_state f64[7|14], (ee mode) mocap_left f64[7], mocap_right f64[7], gripper_ctrl f64[4],
then image.<cam> u8[h, w, 3] per requested camera}, or {"ok": false, "error": "..."}.
"""

import json
import os
import struct
import sys
import traceback

# Anything a library prints must not corrupt the protocol: keep the real stdout for frames and
# send file descriptor 1 to stderr.
_PROTO_OUT = os.fdopen(os.dup(1), "wb", buffering=0)
os.dup2(2, 1)
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from dm_control import mujoco  # noqa: E402
from dm_control.rl import control  # noqa: E402

from gym_aloha.constants import ASSETS_DIR, DT  # noqa: E402
from gym_aloha.tasks import sim as joint_sim  # noqa: E402
from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask  # noqa: E402
from gym_aloha.tasks.sim_end_effector import (  # noqa: E402
    InsertionEndEffectorTask,
    TransferCubeEndEffectorTask,
)
from gym_aloha.utils import sample_box_pose, sample_insertion_pose  # noqa: E402


def _state_obs(task, physics):
    obs = {
        "qpos": task.get_qpos(physics),
        "qvel": task.get_qvel(physics),
        "env_state": task.get_env_state(physics),
    }
    if hasattr(task, "initialize_robots"):  # end-effector tasks
        obs["mocap_left"] = np.concatenate([physics.data.mocap_pos[0], physics.data.mocap_quat[0]])
        obs["mocap_right"] = np.concatenate([physics.data.mocap_pos[1], physics.data.mocap_quat[1]])
        obs["gripper_ctrl"] = physics.data.ctrl.copy()
    return obs



# gym-aloha's tasks, observing without rendering. The end-effector tasks place the objects from
# the episode's seed (gym-aloha's versions draw from numpy's global RNG).
class JointTransferCube(TransferCubeTask):
    def get_observation(self, physics):
        return _state_obs(self, physics)


class JointInsertion(InsertionTask):
    def get_observation(self, physics):
        return _state_obs(self, physics)


class EeTransferCube(TransferCubeEndEffectorTask):
    pose = None

    def initialize_episode(self, physics):
        self.initialize_robots(physics)
        i = physics.model.name2id("red_box_joint", "joint")
        np.copyto(physics.data.qpos[i : i + 7], self.pose)
        base_init = super(TransferCubeEndEffectorTask, self).initialize_episode
        base_init(physics)

    @staticmethod
    def get_env_state(physics):
        return physics.data.qpos.copy()[16:]

    def get_observation(self, physics):
        return _state_obs(self, physics)


class EeInsertion(InsertionEndEffectorTask):
    pose = None

    def initialize_episode(self, physics):
        self.initialize_robots(physics)
        np.copyto(physics.data.qpos[16 : 16 + 14], self.pose)
        base_init = super(InsertionEndEffectorTask, self).initialize_episode
        base_init(physics)

    @staticmethod
    def get_env_state(physics):
        return physics.data.qpos.copy()[16:]

    def get_observation(self, physics):
        return _state_obs(self, physics)


WELD_SOLIMP = [0.9, 0.95, 0.001, 0.5, 2.0]

TASKS = {
    ("transfer_cube", "joint"): ("bimanual_viperx_transfer_cube.xml", JointTransferCube),
    ("insertion", "joint"): ("bimanual_viperx_insertion.xml", JointInsertion),
    ("transfer_cube", "ee"): ("bimanual_viperx_end_effector_transfer_cube.xml", EeTransferCube),
    ("insertion", "ee"): ("bimanual_viperx_end_effector_insertion.xml", EeInsertion),
}


def initial_pose(task, seed):
    """The object pose gym-aloha's AlohaEnv.reset(seed) draws."""
    if task == "transfer_cube":
        return sample_box_pose(seed)
    return np.concatenate(sample_insertion_pose(seed))


def apply_quality(physics, quality):
    """Render settings; must run before the first render of a Physics (contexts are lazy)."""
    if quality == "stock":
        return
    if quality not in ("fast", "fastest"):
        raise ValueError(f"quality `{quality}`: expected stock, fast or fastest")
    physics.model.vis.quality.offsamples = 0
    if quality == "fast":
        physics.model.vis.quality.shadowsize = 1024
    else:
        physics.model.light_castshadow[:] = 0


class Sim:
    def __init__(self):
        self.envs = {}
        self.env = None
        self.mode = None
        self.step_count = 0
        self.quality = None

    def _env(self, task, mode, quality):
        key = (task, mode, quality)
        if key not in self.envs:
            if (task, mode) not in TASKS:
                raise ValueError(f"task `{task}` mode `{mode}`: tasks are transfer_cube, insertion")
            xml, cls = TASKS[(task, mode)]
            physics = mujoco.Physics.from_xml_path(str(ASSETS_DIR / xml))
            apply_quality(physics, quality)
            if mode == "ee":
                # The shipped welds (solimp .25 .25 .001) are so soft under MuJoCo 3 that the
                # fingertips stay 2-3 cm above the waypoints and miss the grasp; MuJoCo's default
                # impedance lets them track. Only the planning env changes: the recorded replay
                # runs in gym-aloha's joint env as shipped.
                physics.model.eq_solimp[:] = WELD_SOLIMP
            self.envs[key] = control.Environment(
                physics, cls(), float("inf"), control_timestep=DT, n_sub_steps=None, flat_observation=False
            )
        return self.envs[key]

    def reset(self, h):
        task, mode = h["task"], h.get("mode", "joint")
        seed = int(h["seed"])
        env = self._env(task, mode, h.get("quality", "stock"))
        pose = initial_pose(task, seed)
        env.task.random.seed(seed)
        if mode == "joint":
            joint_sim.BOX_POSE[0] = pose  # gym-aloha's joint tasks read the pose from here
        else:
            env.task.pose = pose
        ts = env.reset()
        self.env, self.mode, self.step_count = env, mode, 0
        return ts.observation, 0.0

    def step(self, action):
        if self.env is None:
            raise ValueError("step before reset")
        want = 14 if self.mode == "joint" else 16
        if action.shape != (want,):
            raise ValueError(f"action has shape {list(action.shape)}, the {self.mode} env takes [{want}]")
        if not np.all(np.isfinite(action)):
            raise ValueError("action holds NaN or inf")
        ts = self.env.step(action)
        self.step_count += 1
        return ts.observation, float(ts.reward or 0.0)

    def images(self, h):
        cams = h.get("cameras") or []
        if not cams:
            return {}
        if self.env is None:
            raise ValueError("render before reset")
        height, width = int(h.get("height", 480)), int(h.get("width", 640))
        physics = self.env.physics
        return {c: physics.render(height=height, width=width, camera_id=c) for c in cams}


def read_exact(f, n):
    buf = b""
    while len(buf) < n:
        chunk = f.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def read_frame(f):
    head = read_exact(f, 4)
    if head is None:
        return None
    (n,) = struct.unpack("<I", head)
    data = read_exact(f, n)
    if data is None:
        return None
    (hl,) = struct.unpack("<I", data[:4])
    header = json.loads(data[4 : 4 + hl].decode())
    body = memoryview(data)[4 + hl :]
    tensors, off = {}, 0
    for t in header.get("tensors", []):
        dtype = {"f64": "<f8", "u8": "u1"}[t["dtype"]]
        count = int(np.prod(t["shape"]))
        size = count * np.dtype(dtype).itemsize
        tensors[t["name"]] = np.frombuffer(body[off : off + size], dtype=dtype).reshape(t["shape"])
        off += size
    return header, tensors


def write_frame(header, tensors=()):
    specs, parts = [], []
    for name, arr in tensors:
        if arr.dtype == np.uint8:
            dtype, raw = "u8", np.ascontiguousarray(arr).tobytes()
        else:
            dtype, raw = "f64", np.ascontiguousarray(arr, dtype="<f8").tobytes()
        specs.append({"name": name, "dtype": dtype, "shape": list(arr.shape)})
        parts.append(raw)
    header = dict(header, tensors=specs)
    h = json.dumps(header).encode()
    body = b"".join(parts)
    _PROTO_OUT.write(struct.pack("<II", 4 + len(h) + len(body), len(h)) + h + body)


def reply(sim, obs, reward, h):
    tensors = [(k, np.asarray(obs[k], dtype=np.float64)) for k in obs]
    for cam, img in sim.images(h).items():
        tensors.append((f"image.{cam}", img))
    write_frame({"ok": True, "reward": reward, "step": sim.step_count}, tensors)


def main():
    sim = Sim()
    stdin = sys.stdin.buffer
    last = {}
    while True:
        msg = read_frame(stdin)
        if msg is None:
            return
        h, tensors = msg
        cmd = h.get("cmd")
        try:
            if cmd == "reset":
                last = h
                obs, r = sim.reset(h)
                reply(sim, obs, r, h)
            elif cmd == "step":
                obs, r = sim.step(tensors["action"])
                # Cameras and size as at reset unless the step names its own.
                reply(sim, obs, r, {**last, **{k: v for k, v in h.items() if k != "tensors"}})
            elif cmd == "render":
                write_frame({"ok": True, "step": sim.step_count}, [(f"image.{c}", i) for c, i in sim.images(h).items()])
            elif cmd == "close":
                write_frame({"ok": True})
                return
            else:
                raise ValueError(f"unknown command {cmd!r}")
        except Exception as e:  # reported to the client, which decides what is fatal
            traceback.print_exc(file=sys.stderr)
            write_frame({"ok": False, "error": f"{type(e).__name__}: {e}"})


if __name__ == "__main__":
    main()
