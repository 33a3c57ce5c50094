#!/usr/bin/env python3
"""Tests of the LIBERO client against a fake PolicyService and a fake LIBERO environment.

Needs grpcio, grpcio-tools and numpy only (no libero, no MuJoCo). Run with either
    python -m pytest scripts/libero_client
    python scripts/libero_client/test_libero_client.py
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import pathlib
import shutil
import socket
import sys
import tempfile
import threading
import unittest
from concurrent import futures
from unittest import mock

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import libero_client as lc  # noqa: E402

try:
    import grpc
    import grpc_tools  # noqa: F401
except ImportError as exc:  # pragma: no cover - reported, not hidden
    raise SystemExit(
        f"these tests need grpcio and grpcio-tools ({exc}): pip install grpcio==1.85.1 grpcio-tools==1.85.1 numpy"
    )

_STUB_DIR = tempfile.mkdtemp(prefix="sgwam-libero-client-test-stubs.")
PB2, PB2_GRPC = lc.load_stubs(lc.DEFAULT_PROTO, _STUB_DIR)


def tearDownModule():
    shutil.rmtree(_STUB_DIR, ignore_errors=True)


# ------------------------------------------------------------------------------------------
# Fakes
# ------------------------------------------------------------------------------------------


def chunk_for_query(q: int, horizon: int, action_dim: int) -> np.ndarray:
    """Chunk number q: row t is [q, t, 0.5, -0.25, 0.125, q + t, +1 or -1 ...]; exact in f32."""
    chunk = np.zeros((horizon, action_dim), dtype=np.float32)
    for t in range(horizon):
        row = [float(q), float(t), 0.5, -0.25, 0.125, float(q + t), 1.0 if (q + t) % 2 else -1.0]
        chunk[t, : min(action_dim, 7)] = row[: min(action_dim, 7)]
    return chunk


class FakePolicyService(PB2_GRPC.PolicyServiceServicer):
    """Records requests; answers chunk_for_query(#request) or a deliberately broken reply."""

    def __init__(self, horizon=8, action_dim=7, views=2, break_reply=None):
        self.horizon, self.action_dim, self.views = horizon, action_dim, views
        self.break_reply = break_reply  # None, "short", "long", "horizon0"
        self.requests = []
        self._lock = threading.Lock()

    def Infer(self, request, context):
        with self._lock:
            q = len(self.requests)
            self.requests.append(request)
        chunk = chunk_for_query(q, self.horizon, self.action_dim)
        values = chunk.ravel().tolist()
        horizon = self.horizon
        if self.break_reply == "short":
            values = values[:-1]
        elif self.break_reply == "long":
            values = values + [0.0]
        elif self.break_reply == "horizon0":
            horizon = 0
        return PB2.InferResponse(
            horizon=horizon,
            action_dim=self.action_dim,
            actions=values,
            batch_size=1,
            queue_ms=0.25,
            compute_ms=1.5,
        )

    def GetPolicyInfo(self, request, context):
        return PB2.GetPolicyInfoResponse(
            checkpoint="/fake/ckpt",
            step=1234,
            horizon=self.horizon,
            action_dim=self.action_dim,
            views=self.views,
            integration_steps=10,
            requests=len(self.requests),
            batches=len(self.requests),
            device="cpu",
        )


@contextlib.contextmanager
def fake_server(**kwargs):
    service = FakePolicyService(**kwargs)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    PB2_GRPC.add_PolicyServiceServicer_to_server(service, server)
    port = server.add_insecure_port("127.0.0.1:0")
    assert port, "could not bind a loopback port"
    server.start()
    try:
        yield service, f"127.0.0.1:{port}"
    finally:
        server.stop(grace=None)


class FakeLiberoEnv:
    """LIBERO's env interface: reset(), set_init_state(s) -> obs, step(a) -> (obs, r, done, info).

    Every observation carries fresh random camera images (main and wrist of different,
    non-square sizes) so that a request can be matched to the observation it was built from.
    The task "succeeds" (done=True) at policy step `succeed_at` (warm-up steps not counted).
    """

    def __init__(self, main_hw=(256, 256), wrist_hw=(96, 128), num_wait=lc.NUM_WAIT_STEPS, succeed_at=None, seed=0):
        self.main_hw, self.wrist_hw = main_hw, wrist_hw
        self.num_wait, self.succeed_at = num_wait, succeed_at
        self.rng = np.random.default_rng(seed)
        self.actions = []
        self.observations = []
        self.resets = 0
        self.init_states = []
        self.closed = False

    def _obs(self):
        h, w = self.main_hw
        wh, ww = self.wrist_hw
        obs = {
            lc.MAIN_VIEW_KEY: self.rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
            lc.WRIST_VIEW_KEY: self.rng.integers(0, 256, size=(wh, ww, 3), dtype=np.uint8),
            "robot0_eef_pos": np.array([0.1, 0.2, 0.3]),
            "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
            "robot0_gripper_qpos": np.array([0.04, -0.04]),
        }
        self.observations.append(obs)
        return obs

    def seed(self, seed):
        pass

    def reset(self):
        self.resets += 1
        self.actions.clear()
        self.observations.clear()
        return self._obs()

    def set_init_state(self, state):
        self.init_states.append(state)
        self.observations.clear()
        return self._obs()

    def step(self, action):
        assert isinstance(action, list) and len(action) == 7, action
        self.actions.append(list(action))
        policy_steps = len(self.actions) - self.num_wait
        done = self.succeed_at is not None and policy_steps == self.succeed_at
        return self._obs(), 0.0, done, {}

    def close(self):
        self.closed = True


def rot180_reference(img):
    """180-degree turn written independently of the client: flip rows, then columns."""
    return np.ascontiguousarray(np.flip(np.flip(img, axis=0), axis=1))


# ------------------------------------------------------------------------------------------
# Tests
# ------------------------------------------------------------------------------------------


class PolicyClientTest(unittest.TestCase):
    def test_infer_sends_both_views_and_instruction_and_decodes_chunk(self):
        with fake_server(horizon=8) as (service, addr):
            client = lc.PolicyClient(addr, connect_timeout_s=5, stub_cache_dir=_STUB_DIR)
            self.assertEqual(client.policy_info["horizon"], 8)
            self.assertEqual(client.policy_info["views"], 2)
            main = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)  # H=4, W=6
            wrist = np.full((2, 3, 3), 200, dtype=np.uint8)
            chunk = client.infer({"images": [main, wrist], "prompt": "put the bowl on the plate", "state": [1.5, 2.0]})
            client.close()
        self.assertEqual(len(service.requests), 1)
        req = service.requests[0]
        self.assertEqual(req.instruction, "put the bowl on the plate")
        self.assertEqual(len(req.images), 2)
        self.assertEqual((req.images[0].height, req.images[0].width), (4, 6))
        self.assertEqual(req.images[0].rgb, main.tobytes())
        self.assertEqual((req.images[1].height, req.images[1].width), (2, 3))
        self.assertEqual(req.images[1].rgb, wrist.tobytes())
        self.assertEqual(list(req.state), [1.5, 2.0])
        self.assertEqual(chunk.shape, (8, 7))
        self.assertEqual(chunk.dtype, np.float32)
        np.testing.assert_array_equal(chunk, chunk_for_query(0, 8, 7))
        # Row-major decoding: row t, column 1 holds t (a column-major mix-up would not).
        np.testing.assert_array_equal(chunk[:, 1], np.arange(8, dtype=np.float32))
        self.assertEqual(client.last_reply, {"batch_size": 1, "queue_ms": 0.25, "compute_ms": 1.5})

    def test_wrong_sized_reply_is_an_error_naming_the_field(self):
        for mode in ("short", "long"):
            with self.subTest(mode=mode), fake_server(break_reply=mode) as (_, addr):
                client = lc.PolicyClient(addr, connect_timeout_s=5, stub_cache_dir=_STUB_DIR)
                img = np.zeros((8, 8, 3), np.uint8)
                with self.assertRaises(lc.PolicyReplyError) as cm:
                    client.infer({"images": [img, img], "prompt": "x"})
                client.close()
                msg = str(cm.exception)
                self.assertIn("InferResponse.actions", msg)
                self.assertIn("55" if mode == "short" else "57", msg)
                self.assertIn("8 x 7 = 56", msg)

    def test_zero_horizon_reply_is_an_error_naming_horizon(self):
        with fake_server(break_reply="horizon0") as (_, addr):
            client = lc.PolicyClient(addr, connect_timeout_s=5, stub_cache_dir=_STUB_DIR)
            img = np.zeros((8, 8, 3), np.uint8)
            with self.assertRaisesRegex(lc.PolicyReplyError, r"InferResponse\.horizon"):
                client.infer({"images": [img, img], "prompt": "x"})
            client.close()

    def test_bad_images_are_rejected_before_sending(self):
        with fake_server() as (service, addr):
            client = lc.PolicyClient(addr, connect_timeout_s=5, stub_cache_dir=_STUB_DIR)
            good = np.zeros((8, 8, 3), np.uint8)
            with self.assertRaisesRegex(ValueError, r"images\"\]\[1\].*3"):
                client.infer({"images": [good, np.zeros((8, 8), np.uint8)], "prompt": "x"})
            with self.assertRaisesRegex(ValueError, "expects 2 views"):
                client.infer({"images": [good], "prompt": "x"})
            with self.assertRaisesRegex(ValueError, "prompt"):
                client.infer({"images": [good, good], "prompt": ""})
            client.close()
        self.assertEqual(service.requests, [])

    def test_unreachable_server_is_a_clear_error(self):
        with socket.socket() as s:  # a loopback port with nothing listening on it
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        with self.assertRaises(lc.ServerUnavailable) as cm:
            lc.PolicyClient(f"127.0.0.1:{port}", connect_timeout_s=1, stub_cache_dir=_STUB_DIR)
        self.assertIn(f"127.0.0.1:{port}", str(cm.exception))

    def test_stubs_are_generated_into_the_cache_dir_only(self):
        gen = list(pathlib.Path(_STUB_DIR).rglob("policy_pb2*.py"))
        self.assertEqual(sorted(p.name for p in gen), ["policy_pb2.py", "policy_pb2_grpc.py"])
        self.assertFalse(list(HERE.rglob("policy_pb2*.py")), "generated code leaked into the repository")


class EpisodeTest(unittest.TestCase):
    def _run(self, env, horizon=8, replan=3, max_steps=20, gripper="raw"):
        with fake_server(horizon=horizon) as (service, addr):
            client = lc.PolicyClient(addr, connect_timeout_s=5, stub_cache_dir=_STUB_DIR)
            frames = []
            result = lc.run_episode(
                env, client, "open the drawer", init_state="STATE-0",
                max_steps=max_steps, replan_steps=replan, gripper=gripper, frames=frames,
            )
            client.close()
        return result, service, frames

    def test_executes_replan_steps_of_each_chunk_and_sends_the_current_views(self):
        env = FakeLiberoEnv(succeed_at=None)
        result, service, frames = self._run(env, horizon=8, replan=3, max_steps=20)
        self.assertFalse(result.success)
        self.assertEqual(result.steps, 20)
        self.assertEqual(result.queries, math.ceil(20 / 3))
        self.assertEqual(len(service.requests), 7)
        self.assertEqual(env.init_states, ["STATE-0"])
        self.assertEqual(env.resets, 1)
        # 10 warm-up no-ops, then rows 0..2 of chunk 0, rows 0..2 of chunk 1, ...
        self.assertEqual(env.actions[:10], [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]] * 10)
        executed = np.array(env.actions[10:])
        self.assertEqual(executed.shape, (20, 7))
        expected = np.concatenate([chunk_for_query(q, 8, 7)[:3] for q in range(7)])[:20]
        np.testing.assert_array_equal(executed, expected)
        # Request q was built from the observation after 10 + 3q steps, both views turned 180°.
        for q, req in enumerate(service.requests):
            obs = env.observations[10 + 3 * q]
            self.assertEqual(req.instruction, "open the drawer")
            self.assertEqual(len(req.images), 2)
            main, wrist = req.images
            self.assertEqual((main.height, main.width), (256, 256))
            self.assertEqual((wrist.height, wrist.width), (96, 128))
            self.assertEqual(len(main.rgb), 256 * 256 * 3)
            self.assertEqual(main.rgb, rot180_reference(obs[lc.MAIN_VIEW_KEY]).tobytes())
            self.assertEqual(wrist.rgb, rot180_reference(obs[lc.WRIST_VIEW_KEY]).tobytes())
            self.assertNotEqual(main.rgb, obs[lc.MAIN_VIEW_KEY].tobytes())  # it was turned
            np.testing.assert_allclose(list(req.state), [0.1, 0.2, 0.3, 0, 0, 0, 0.04, -0.04], atol=1e-6)
        # One video frame per policy step: the turned main view.
        self.assertEqual(len(frames), 20)
        np.testing.assert_array_equal(frames[4], rot180_reference(env.observations[14][lc.MAIN_VIEW_KEY]))

    def test_success_stops_the_episode(self):
        env = FakeLiberoEnv(succeed_at=7)
        result, service, _ = self._run(env, horizon=8, replan=3, max_steps=50)
        self.assertTrue(result.success)
        self.assertEqual(result.steps, 7)
        self.assertEqual(result.queries, 3)
        self.assertEqual(len(env.actions), 10 + 7)

    def test_replan_equal_to_horizon_uses_whole_chunks(self):
        env = FakeLiberoEnv()
        result, service, _ = self._run(env, horizon=4, replan=4, max_steps=8)
        self.assertEqual(result.queries, 2)
        np.testing.assert_array_equal(
            np.array(env.actions[10:]), np.concatenate([chunk_for_query(0, 4, 7), chunk_for_query(1, 4, 7)])
        )

    def test_horizon_shorter_than_replan_steps_is_an_error(self):
        with self.assertRaisesRegex(lc.PolicyReplyError, r"horizon is 4, fewer than --replan-steps 5"):
            self._run(FakeLiberoEnv(), horizon=4, replan=5)

    def test_gripper_modes(self):
        self.assertEqual(lc.to_env_action([0, 0, 0, 0, 0, 0, 0.3])[-1], 0.3)
        self.assertEqual(lc.to_env_action([0, 0, 0, 0, 0, 0, 0.3], "binarize")[-1], 1.0)
        self.assertEqual(lc.to_env_action([0, 0, 0, 0, 0, 0, -0.2], "binarize")[-1], -1.0)
        self.assertEqual(lc.to_env_action([0, 0, 0, 0, 0, 0, 1.0], "invert01")[-1], -1.0)  # 1 = open
        self.assertEqual(lc.to_env_action([0, 0, 0, 0, 0, 0, 0.0], "invert01")[-1], 1.0)
        with self.assertRaises(lc.PolicyReplyError):
            lc.to_env_action([0, 0, 0])


class StatsTest(unittest.TestCase):
    def test_wilson_interval_known_values(self):
        for (k, n), (lo, hi) in {
            (5, 10): (0.2366, 0.7634),
            (0, 10): (0.0, 0.2775),
            (10, 10): (0.7225, 1.0),
            (45, 50): (0.7864, 0.9565),
        }.items():
            got = lc.wilson_interval(k, n)
            self.assertAlmostEqual(got[0], lo, places=4, msg=(k, n))
            self.assertAlmostEqual(got[1], hi, places=4, msg=(k, n))
        self.assertEqual(lc.wilson_interval(0, 0), [0.0, 1.0])

    def test_axis_angle(self):
        half = math.pi / 4  # 90 degrees about z
        aa = lc.quat_xyzw_to_axis_angle([0, 0, math.sin(half), math.cos(half)])
        np.testing.assert_allclose(aa, [0, 0, math.pi / 2], atol=1e-9)


class _FakeTask:
    def __init__(self, i):
        self.name = f"task_{i}"
        self.language = f"do thing {i}"


class _FakeSuite:
    """LiberoSuite's interface over FakeLiberoEnv: task 0 succeeds at step 4, task 1 never."""

    envs = []

    def __init__(self, suite_name, assets_dir=None):
        self.name = suite_name
        self.n_tasks = 2
        self.max_steps = lc.SUITE_MAX_STEPS[suite_name]
        self.assets_dir = pathlib.Path("/fake/assets")

    def task(self, task_id):
        return _FakeTask(task_id)

    def init_states(self, task_id):
        return [f"s{task_id}-{i}" for i in range(50)]

    def make_env(self, task, resolution, seed):
        env = FakeLiberoEnv(main_hw=(resolution, resolution), wrist_hw=(resolution, resolution),
                            succeed_at=4 if task.name == "task_0" else None)
        _FakeSuite.envs.append(env)
        return env


class CliTest(unittest.TestCase):
    def test_cli_counts_success_per_task_and_suite_and_writes_json(self):
        _FakeSuite.envs = []
        with tempfile.TemporaryDirectory() as tmp, fake_server(horizon=8) as (service, addr):
            out = pathlib.Path(tmp) / "results.json"
            stdout = io.StringIO()
            with mock.patch.object(lc, "LiberoSuite", _FakeSuite), \
                    mock.patch.object(lc, "check_rendering", lambda: "egl"), \
                    mock.patch.object(lc, "_benchmark_root", lambda: pathlib.Path("/fake")), \
                    contextlib.redirect_stdout(stdout):
                rc = lc.main([
                    "--server", addr, "--suite", "libero_spatial", "--episodes-per-task", "3",
                    "--replan-steps", "5", "--max-steps", "12", "--out", str(out),
                    "--stub-cache", _STUB_DIR, "--resolution", "64",
                ])
            self.assertEqual(rc, 0, stdout.getvalue())
            res = json.loads(out.read_text())
        self.assertTrue(res["complete"])
        (suite,) = res["suites"]
        self.assertEqual(suite["suite"], "libero_spatial")
        t0, t1 = suite["tasks"]
        self.assertEqual((t0["episodes"], t0["successes"], t0["success_rate"]), (3, 3, 1.0))
        self.assertEqual((t1["episodes"], t1["successes"], t1["success_rate"]), (3, 0, 0.0))
        self.assertEqual(t0["instruction"], "do thing 0")
        self.assertEqual([e["steps"] for e in t0["episode_results"]], [4, 4, 4])
        self.assertEqual([e["queries"] for e in t1["episode_results"]], [3, 3, 3])  # ceil(12 / 5)
        self.assertEqual(suite["summary"]["episodes"], 6)
        self.assertEqual(suite["summary"]["successes"], 3)
        np.testing.assert_allclose(suite["summary"]["wilson95"], lc.wilson_interval(3, 6))
        self.assertAlmostEqual(t1["wilson95"][0], 0.0, places=12)
        self.assertAlmostEqual(t1["wilson95"][1], 0.5615, places=4)  # Wilson upper bound of 0/3
        # Each episode started from its own fixed initial state; every env was closed.
        self.assertEqual([e.init_states for e in _FakeSuite.envs], [["s0-0", "s0-1", "s0-2"], ["s1-0", "s1-1", "s1-2"]])
        self.assertTrue(all(e.closed for e in _FakeSuite.envs))
        # 6 episodes: task 0 asks once per episode (success at step 4), task 1 three times.
        self.assertEqual(len(service.requests), 3 * 1 + 3 * 3)
        self.assertEqual({r.images[0].height for r in service.requests}, {64})
        text = stdout.getvalue()
        self.assertIn("3/3", text)
        self.assertIn("3/6", text)

    def test_missing_libero_is_a_clear_error(self):
        stderr = io.StringIO()
        with mock.patch.object(lc, "_find_package_dir", lambda name: None), contextlib.redirect_stderr(stderr):
            rc = lc.main(["--server", "127.0.0.1:1", "--out", os.devnull])
        self.assertEqual(rc, 2)
        self.assertIn("the `libero` package is not installed", stderr.getvalue())

    def test_rendering_failure_is_a_clear_error(self):
        stderr = io.StringIO()

        def broken():
            raise lc.RenderingUnavailable("MuJoCo cannot render offscreen with MUJOCO_GL=egl: boom")

        with mock.patch.object(lc, "_benchmark_root", lambda: pathlib.Path("/fake")), \
                mock.patch.object(lc, "check_rendering", broken), contextlib.redirect_stderr(stderr):
            rc = lc.main(["--server", "127.0.0.1:1", "--out", os.devnull])
        self.assertEqual(rc, 2)
        self.assertIn("cannot render offscreen", stderr.getvalue())


if __name__ == "__main__":
    unittest.main(verbosity=2)
