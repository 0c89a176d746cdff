#!/usr/bin/python3
"""forediff's Python bindings end to end, on policies forediff-demos + forediff-train make in seconds:
forediff.Policy gives bitwise the actions forediff-infer writes for the same checkpoint and observation
file (every weight type this machine runs, and zoo); the DP3 adapter with NumPy and torch inputs; and
every bad input is a forediff.Error (a ValueError) with forediff's message, never a crash.

    check_bindings.py --source DIR --scratch DIR --infer TOOL --demos TOOL --train TOOL [TestClass ...]

The forediff package must be importable (PYTHONPATH=<build>/python)."""
import concurrent.futures
import os
import sys
import unittest

import numpy as np

import forediff
import harness
from harness import POINTS, assert_bitwise_equal, run, scratch, train

ARGS, UNITTEST_ARGV = harness.parse_args(__doc__)
from golden import load_safetensors, save_safetensors  # noqa: E402


def setUpModule():
    global FORESIGHT, LOWDIM
    harness.fresh_scratch()
    harness.make_demos()
    FORESIGHT = train("foresight", policy="foresight")
    # A low-dimensional policy with the DDPM sampler, which draws noise at every step.
    LOWDIM = train("lowdim", policy="lowdim", noise_scheduler={"type": "ddpm"})


def load(checkpoint, **settings):
    """forediff.Policy on one thread unless told otherwise: results do not depend on the thread count, and
    on a loaded machine a second thread mostly waits."""
    return forediff.Policy(checkpoint, **dict({"threads": 1}, **settings))


def dp3(checkpoint, **settings):
    return forediff.dp3_policy(checkpoint, **dict({"threads": 1}, **settings))


def observation(policy, batch=2, seed=0):
    rng = np.random.default_rng(seed)
    obs = {"agent_pos": rng.standard_normal((batch, policy.n_obs_steps, policy.state_dim), dtype=np.float32)}
    if policy.uses_point_cloud:
        obs["point_cloud"] = rng.standard_normal(
            (batch, policy.n_obs_steps, POINTS, policy.point_cloud_channels), dtype=np.float32)
    noise = rng.standard_normal((batch, policy.horizon, policy.action_dim), dtype=np.float32)
    return obs, noise


class ParityWithForediffInfer(unittest.TestCase):
    def infer_tool(self, checkpoint, obs, noise, weights, extra=()):
        tensors = dict(obs)
        if noise is not None:
            tensors["noise"] = noise
        save_safetensors(scratch("obs.safetensors"), tensors)
        run([ARGS.infer, "--checkpoint", checkpoint, "--obs", scratch("obs.safetensors"), "--out",
             scratch("act.safetensors"), "--weights", weights, "--threads", "1", *extra])
        return load_safetensors(scratch("act.safetensors"))[0]

    def test_same_actions_as_the_tool_in_every_mode(self):
        modes = forediff.supported_weight_types() + ["zoo"]
        self.assertIn("f32", modes)
        self.assertIn("bf16", modes)
        for checkpoint in (FORESIGHT, LOWDIM):
            for weights in modes:
                with self.subTest(checkpoint=os.path.basename(os.path.dirname(checkpoint)), weights=weights):
                    policy = load(checkpoint, weights=weights)
                    obs, noise = observation(policy)
                    expected = self.infer_tool(checkpoint, obs, noise, weights)
                    out = policy.predict(obs, noise=noise)
                    self.assertEqual(sorted(out), ["action", "action_pred"])
                    for key in out:
                        assert_bitwise_equal(self, out[key], expected[key], key)

    def test_seed_draws_as_the_tool_does(self):
        for checkpoint in (FORESIGHT, LOWDIM):
            policy = load(checkpoint, weights="f32")
            obs, _ = observation(policy)
            expected = self.infer_tool(checkpoint, obs, None, "f32", ["--seed", "5"])
            assert_bitwise_equal(self, policy.predict(obs, seed=5)["action"], expected["action"], "action")

    def test_converted_inputs_and_thread_counts_give_the_same_bits(self):
        policy = load(FORESIGHT, weights="f32")
        obs, noise = observation(policy)
        reference = policy.predict(obs, noise=noise)["action_pred"]
        converted = {"agent_pos": obs["agent_pos"].astype(np.float64),
                     "point_cloud": np.asfortranarray(obs["point_cloud"])}
        strided = np.zeros((2, policy.horizon, policy.action_dim * 2), np.float32)
        strided[:, :, ::2] = noise
        got = policy.predict(converted, noise=strided[:, :, ::2])["action_pred"]
        assert_bitwise_equal(self, got, reference, "float64, Fortran-order and strided inputs")
        policy.threads = 2
        self.assertEqual(policy.threads, 2)
        assert_bitwise_equal(self, policy.predict(obs, noise=noise)["action_pred"], reference, "two threads")

    def test_plans_are_cached_per_batch_and_point_count(self):
        policy = load(FORESIGHT, weights="bf16")
        self.assertEqual(policy.cached_plans, [])
        for batch in (2, 1, 2):
            obs, noise = observation(policy, batch=batch)
            out = policy.predict(obs, noise=noise)
            self.assertEqual(out["action"].shape, (batch, policy.n_action_steps, policy.action_dim))
            self.assertEqual(out["action_pred"].shape, (batch, policy.horizon, policy.action_dim))
        self.assertEqual(policy.cached_plans, [(1, POINTS), (2, POINTS)])
        policy.clear_plans()
        self.assertEqual(policy.cached_plans, [])

    def test_python_threads_share_a_policy(self):
        # predict releases the GIL and runs one call per policy at a time: concurrent calls give the
        # serial results.
        policy, other = load(FORESIGHT, weights="bf16"), load(FORESIGHT, weights="f32")
        cases = [observation(policy, seed=s) for s in range(4)]
        serial = [policy.predict(obs, noise=noise)["action"] for obs, noise in cases]
        with concurrent.futures.ThreadPoolExecutor(4) as pool:
            futures = [pool.submit(policy.predict, obs, noise=noise) for obs, noise in cases]
            futures += [pool.submit(other.predict, obs, noise=noise) for obs, noise in cases]
            results = [f.result()["action"] for f in futures]
        for got, expected in zip(results, serial):
            assert_bitwise_equal(self, got, expected, "concurrent call")

    def test_the_policy_generator_advances_and_reproduces(self):
        policy = load(FORESIGHT, seed=3)
        obs, _ = observation(policy)
        first, second = policy.predict(obs)["action"], policy.predict(obs)["action"]
        self.assertFalse(np.array_equal(first, second))
        assert_bitwise_equal(self, load(FORESIGHT, seed=3).predict(obs)["action"], first, "same seed")

    def test_config(self):
        policy = load(FORESIGHT, weights="bf16")
        self.assertEqual((policy.policy_kind, policy.weights, policy.threads), ("foresight", "bf16", 1))
        self.assertEqual((policy.horizon, policy.n_obs_steps, policy.n_action_steps), (8, 2, 4))
        self.assertEqual((policy.num_points, policy.point_cloud_channels), (POINTS, 6))
        self.assertEqual(policy.num_inference_steps, 3)
        self.assertEqual(policy.config["down_dims"], [16, 32])
        self.assertEqual(policy.config["action_dim"], policy.action_dim)
        self.assertEqual(policy.config["state_dim"], policy.state_dim)
        self.assertTrue(policy.kernels)
        self.assertIn("foresight", repr(policy))
        lowdim = load(LOWDIM, weights="zoo")
        self.assertEqual((lowdim.policy_kind, lowdim.uses_point_cloud, lowdim.point_cloud_channels),
                         ("lowdim", False, None))
        self.assertEqual(lowdim.kernels, "module forward")
        self.assertEqual(lowdim.cached_plans, [])


class DP3Adapter(unittest.TestCase):
    def test_numpy_in_numpy_out(self):
        policy = dp3(FORESIGHT, weights="f32", seed=4)
        obs, _ = observation(policy.policy)
        obs["imagin_robot"] = np.zeros((2, 2, 5, 7))  # keys the policy does not read are ignored
        out = policy.predict_action(obs)
        expected = load(FORESIGHT, weights="f32", seed=4).predict(obs)
        self.assertEqual(sorted(out), ["action", "action_pred"])
        for key in out:
            self.assertIsInstance(out[key], np.ndarray)
            assert_bitwise_equal(self, out[key], expected[key], key)
        # Frames beyond n_obs_steps are dropped, as DP3's predict_action drops them.
        longer = {k: np.concatenate([v, v[:, :1]], axis=1) for k, v in obs.items() if k != "imagin_robot"}
        again = dp3(FORESIGHT, weights="f32", seed=4).predict_action(longer)
        assert_bitwise_equal(self, again["action"], expected["action"], "three frames")
        self.assertIs(policy.eval(), policy)
        self.assertIs(policy.to("cuda:0"), policy)
        policy.reset()
        self.assertEqual((policy.n_obs_steps, policy.n_action_steps), (2, 4))

    def test_numpy_only_never_imports_torch(self):
        code = ("import sys, numpy as np, forediff\n"
                f"p = forediff.dp3_policy({LOWDIM!r}, threads=1)\n"
                "ap = np.zeros((1, p.n_obs_steps, p.policy.state_dim), np.float32)\n"
                "out = p.predict_action({'agent_pos': ap})\n"
                "assert out['action'].shape == (1, p.n_action_steps, p.action_dim)\n"
                "assert 'torch' not in sys.modules, 'torch was imported'\n")
        run([sys.executable, "-c", code])

    def test_torch_in_torch_out(self):
        try:
            import torch
        except ImportError:
            self.skipTest("torch is not installed")
        policy = dp3(FORESIGHT, weights="bf16", seed=1)
        obs, _ = observation(policy.policy)
        expected = load(FORESIGHT, weights="bf16", seed=1).predict(obs)
        tensors = {k: torch.from_numpy(v) for k, v in obs.items()}
        tensors["agent_pos"].requires_grad_(True)  # as a training script may hand it over
        out = policy.predict_action(tensors)
        for key in ("action", "action_pred"):
            self.assertIsInstance(out[key], torch.Tensor)
            self.assertEqual((out[key].dtype, out[key].device.type), (torch.float32, "cpu"))
            assert_bitwise_equal(self, out[key].numpy(), expected[key], key)
        self.assertEqual((policy.device, policy.dtype), (torch.device("cpu"), torch.float32))
        # float64 and non-contiguous inputs: converted in, results in the input's dtype.
        doubles = {"agent_pos": torch.from_numpy(obs["agent_pos"]).double(),
                   "point_cloud": torch.from_numpy(obs["point_cloud"]).transpose(0, 1).contiguous()
                   .transpose(0, 1)}
        again = dp3(FORESIGHT, weights="bf16", seed=1).predict_action(doubles)
        self.assertEqual(again["action"].dtype, torch.float64)
        assert_bitwise_equal(self, again["action"].float().numpy(), expected["action"], "float64 inputs")


class Errors(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.policy = load(FORESIGHT, weights="f32")
        cls.obs, cls.noise = observation(cls.policy)

    def expect_error(self, needle, call):
        with self.assertRaises(forediff.Error) as caught:
            call()
        self.assertIsInstance(caught.exception, ValueError)
        self.assertIn(needle, str(caught.exception))

    def predict_with(self, noise=None, **changes):
        obs = {k: v for k, v in dict(self.obs, **changes).items() if v is not None}
        return lambda: self.policy.predict(obs, noise=noise)

    def test_wrong_shapes(self):
        ap, pc = self.obs["agent_pos"], self.obs["point_cloud"]
        self.expect_error("n_obs_steps", self.predict_with(agent_pos=np.concatenate([ap, ap[:, :1]], axis=1)))
        self.expect_error("state_dim", self.predict_with(agent_pos=ap[:, :, :-1]))
        self.expect_error("expected 3 dimensions", self.predict_with(agent_pos=ap[0]))
        self.expect_error("batch size 0", self.predict_with(agent_pos=ap[:0], point_cloud=pc[:0]))
        self.expect_error("point_cloud", self.predict_with(point_cloud=pc[:1]))
        self.expect_error("channels", self.predict_with(point_cloud=pc[..., :3]))
        self.expect_error("expected 4 dimensions", self.predict_with(point_cloud=pc[0]))
        self.expect_error("noise", self.predict_with(noise=self.noise[:, :-1]))

    def test_wrong_dtypes(self):
        self.expect_error("dtype int64", self.predict_with(agent_pos=self.obs["agent_pos"].astype(np.int64)))
        self.expect_error("dtype bool", self.predict_with(point_cloud=self.obs["point_cloud"] > 0))
        self.expect_error("obs['agent_pos']", self.predict_with(agent_pos="not an array"))
        self.expect_error("noise", self.predict_with(noise=[[1, 2], [3]]))
        with self.assertRaises(TypeError):
            self.policy.predict([self.obs["agent_pos"]])

    def test_non_finite_values(self):
        ap, pc, noise = self.obs["agent_pos"].copy(), self.obs["point_cloud"].copy(), self.noise.copy()
        ap[1, 0, 3] = np.nan
        pc[0, 1, 2, 0] = np.inf
        noise[0, 0, 0] = -np.inf
        self.expect_error("'agent_pos' holds a non-finite value", self.predict_with(agent_pos=ap))
        self.expect_error("'point_cloud' holds a non-finite value", self.predict_with(point_cloud=pc))
        self.expect_error("'noise' holds a non-finite value", self.predict_with(noise=noise))
        with np.errstate(over="ignore"):  # float64 beyond float32's range converts to infinity
            huge = np.full_like(ap, 1e300, dtype=np.float64)
            self.expect_error("non-finite", self.predict_with(agent_pos=huge))

    def test_missing_keys(self):
        self.expect_error("agent_pos", self.predict_with(agent_pos=None))
        self.expect_error("point_cloud", self.predict_with(point_cloud=None))
        self.expect_error("agent_pos", lambda: dp3(FORESIGHT).predict_action({}))

    def test_bad_files_and_settings(self):
        self.expect_error("does_not_exist", lambda: forediff.Policy(scratch("does_not_exist.safetensors")))
        with open(scratch("garbage.safetensors"), "w") as f:
            f.write("not a safetensors file")
        self.expect_error("garbage.safetensors", lambda: forediff.Policy(scratch("garbage.safetensors")))
        self.expect_error("expected f32, bf16", lambda: load(FORESIGHT, weights="int4"))
        for weights in ("bf16-amx", "int8-amx", "bf16-avx512", "int8-vnni"):
            if weights not in forediff.supported_weight_types():
                self.expect_error("which this machine does not offer",
                                  lambda: load(FORESIGHT, weights=weights))
        self.expect_error("threads", lambda: load(FORESIGHT, threads=-1))
        self.expect_error("seed", lambda: load(FORESIGHT, seed=-1))
        self.expect_error("seed", lambda: self.policy.predict(self.obs, seed=-2))

    def test_the_policy_still_works_after_errors(self):
        before = self.policy.predict(self.obs, noise=self.noise)["action"]
        self.test_wrong_shapes()
        self.test_non_finite_values()
        after = self.policy.predict(self.obs, noise=self.noise)["action"]
        assert_bitwise_equal(self, after, before, "after errors")


if __name__ == "__main__":
    unittest.main(argv=[sys.argv[0], "-v"] + UNITTEST_ARGV)
