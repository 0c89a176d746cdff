#!/usr/bin/python3
"""forediff's deployment path from Python: forediff.Camera and forediff.CloudPipeline against a NumPy twin
of the back-projection and against the clouds a MetaWorld environment recorded, forediff.PolicyRunner
against Policy.predict on the same observation window and seed, and every bad input a forediff.Error.

    check_deploy.py --source DIR --scratch DIR --infer TOOL --demos TOOL --train TOOL
                    [--metaworld ON|OFF] [--metaworld-assets DIR] [TestClass ...]

MetaWorldClouds needs forediff-demos built with MetaWorld (--metaworld ON) and MetaWorld's scenes
($FOREDIFF_METAWORLD_ASSETS, else --metaworld-assets); without them it skips, printing why. The forediff
package must be importable (PYTHONPATH=<build>/python)."""
import json
import os
import sys
import unittest

import numpy as np

import forediff
import harness
from harness import assert_bitwise_equal, scratch, train

ARGS, UNITTEST_ARGV = harness.parse_args(__doc__, [
    ("--metaworld", {"default": "OFF", "help": "whether forediff-demos was built with MetaWorld"}),
    ("--metaworld-assets", {"default": "", "help": "MetaWorld's assets_v2 folder as configured"})])

# A small camera: 6 x 8 pixels, principal point off centre.
H, W = 6, 8
K = (50.0, 40.0, 3.5, 2.5)


def rotation(axis, angle):
    """Rodrigues: the rotation by `angle` radians about `axis`."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def pose(axis=(1, 2, 3), angle=0.7, t=(0.1, -0.2, 0.3)):
    m = np.eye(4)
    m[:3, :3] = rotation(axis, angle)
    m[:3, 3] = t
    return m


def backproject(depth_m, intrinsics=K, camera_to_world=np.eye(4)):
    """The NumPy twin of the pipeline's back-projection, every pixel in raster order:
    p = R @ (z * ((u - cx) / fx, (v - cy) / fy, 1)) + t."""
    fx, fy, cx, cy = intrinsics
    v, u = np.mgrid[0:depth_m.shape[0], 0:depth_m.shape[1]]
    z = np.asarray(depth_m, np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(z)], axis=-1) * z[..., None]
    return (rays @ camera_to_world[:3, :3].T + camera_to_world[:3, 3]).reshape(-1, 3)


def farthest_points(points, k):
    """The NumPy twin of farthest point sampling from the first point: each next pick is the point farthest
    (squared distance) from those chosen, the first such on ties."""
    xyz = points[:, :3].astype(np.float64)
    picks = [0]
    d2 = np.sum((xyz - xyz[0]) ** 2, axis=1)
    for _ in range(1, k):
        picks.append(int(np.argmax(d2)))
        d2 = np.minimum(d2, np.sum((xyz - xyz[picks[-1]]) ** 2, axis=1))
    return points[picks]


def random_depth(seed, shape=(H, W), low=0.4, high=1.2):
    return np.random.default_rng(seed).uniform(low, high, shape).astype(np.float32)


def random_color(seed, shape=(H, W)):
    return np.random.default_rng(seed).integers(0, 256, shape + (3,), dtype=np.uint8)


def setUpModule():
    harness.fresh_scratch()


class CameraClouds(unittest.TestCase):
    def assert_close(self, got, expected, what):
        self.assertEqual(got.shape, expected.shape, what)
        self.assertTrue(np.allclose(got, expected, rtol=0, atol=1e-6),
                        f"{what}: largest difference {np.abs(got - expected).max()}")

    def test_a_plane_at_known_depth_gives_the_analytic_points(self):
        depth = np.full((H, W), 0.75, np.float32)
        for camera_to_world in (np.eye(4), pose()):
            camera = forediff.Camera(depth, K, camera_to_world)
            pipeline = forediff.CloudPipeline(num_points=H * W + 2, threads=1)
            cloud = pipeline.run(camera)
            self.assertEqual((cloud.dtype, cloud.shape, pipeline.channels), (np.float32, (H * W + 2, 3), 3))
            # Fewer points than num_points: every pixel in raster order, then zero rows.
            self.assert_close(cloud[:H * W], backproject(depth, K, camera_to_world), "plane")
            self.assertTrue(np.array_equal(cloud[H * W:], np.zeros((2, 3), np.float32)))
            self.assertEqual(pipeline.stats, {"measured": [H * W], "kept": [H * W], "sampled_from": H * W,
                                              "padded": 2})

    def test_random_depth_and_colour(self):
        depth, color, camera_to_world = random_depth(1), random_color(2), pose((0, 1, 0), 2.5)
        cloud = forediff.CloudPipeline(num_points=H * W, color=True).run(
            forediff.Camera(depth, K, camera_to_world, color=color))
        self.assertEqual(cloud.shape, (H * W, 6))
        self.assert_close(cloud[:, :3], backproject(depth, K, camera_to_world), "xyz")
        self.assertTrue(np.array_equal(cloud[:, 3:], color.reshape(-1, 3).astype(np.float32)), "rgb")

    def test_farthest_point_sampling(self):
        depth = random_depth(3)
        points = forediff.CloudPipeline(num_points=H * W).run(forediff.Camera(depth, K))  # every pixel
        cloud = forediff.CloudPipeline(num_points=10).run(forediff.Camera(depth, K))
        assert_bitwise_equal(self, cloud, farthest_points(points, 10), "farthest points")
        seeded = [forediff.CloudPipeline(num_points=10, fps_seed=7).run(forediff.Camera(depth, K))
                  for _ in range(2)]
        assert_bitwise_equal(self, seeded[1], seeded[0], "the same fps_seed")
        self.assertTrue(any(np.array_equal(seeded[0][0], p) for p in points), "a seeded start is a point")

    def test_uint16_and_float_depth(self):
        metres = np.full((H, W), 0.75, np.float32)
        expected = forediff.CloudPipeline(num_points=H * W).run(forediff.Camera(metres, K, pose()))
        # 768 units of 1/1024 m are 0.75 m exactly: the same bits.
        units = np.full((H, W), 768, np.uint16)
        got = forediff.CloudPipeline(num_points=H * W).run(
            forediff.Camera(units, K, pose(), depth_scale=1 / 1024))
        assert_bitwise_equal(self, got, expected, "uint16 at 1/1024 m")
        # Millimetres (the default scale) and the other float dtypes, converted to float32 metres.
        camera = forediff.Camera(np.full((H, W), 750, np.uint16), K, pose())
        self.assertEqual((camera.depth_scale, camera.depth.dtype), (0.001, np.uint16))
        self.assert_close(forediff.CloudPipeline(num_points=H * W).run(camera), expected, "millimetres")
        for dtype in (np.float64, np.float16):
            camera = forediff.Camera(metres.astype(dtype), K, pose())
            self.assertEqual((camera.depth.dtype, camera.depth_scale), (np.float32, None))
            got = forediff.CloudPipeline(num_points=H * W).run(camera)
            assert_bitwise_equal(self, got, expected, str(dtype))
        # Byte-swapped uint16 is converted too.
        swapped = forediff.Camera(units.astype(">u2"), K, pose(), depth_scale=1 / 1024)
        assert_bitwise_equal(self, forediff.CloudPipeline(num_points=H * W).run(swapped), expected, ">u2")

    def test_arrays_are_read_in_place(self):
        depth, color = random_depth(4), random_color(5)
        camera = forediff.Camera(depth, K, color=color)
        self.assertIs(camera.depth, depth)
        self.assertIs(camera.color, color)
        pipeline = forediff.CloudPipeline(num_points=H * W, color=True)
        before = pipeline.run(camera)
        depth[:] = 0.5  # the camera reads the caller's array: the next cloud sees the change
        color[:] = 7
        after = pipeline.run(camera)
        self.assert_close(after[:, :3], backproject(depth), "after writing to the depth array")
        self.assertTrue(np.all(after[:, 3:] == 7))
        self.assertFalse(np.array_equal(before, after))
        units = np.full((H, W), 500, np.uint16)
        camera = forediff.Camera(units, K)
        units[0, 0] = 1000
        cloud = forediff.CloudPipeline(num_points=H * W).run(camera)
        self.assertAlmostEqual(float(cloud[0, 2]), 1.0, places=6)
        self.assertAlmostEqual(float(cloud[1, 2]), 0.5, places=6)

    def test_views_with_strided_or_reversed_rows_are_read_in_place(self):
        big, big_color = random_depth(6, (2 * H, 2 * W + 3)), random_color(7, (2 * H, W + 3))
        pipeline = forediff.CloudPipeline(num_points=H * W, color=True)
        views = {"every other row, a column window": (big[::2, 1:W + 1], big_color[::2, 1:W + 1]),
                 "reversed rows": (big[H - 1::-1, :W], big_color[H - 1::-1, :W])}
        for what, (depth, color) in views.items():
            camera = forediff.Camera(depth, K, color=color)
            self.assertTrue(np.shares_memory(camera.depth, big), what)
            self.assertTrue(np.shares_memory(camera.color, big_color), what)
            expected = pipeline.run(forediff.Camera(depth.copy(), K, color=color.copy()))
            assert_bitwise_equal(self, pipeline.run(camera), expected, what)
        # Pixels that are not packed, and Fortran order, are converted (once, at construction).
        converted = {"every other column": big[:H, ::2][:, :W],
                     "Fortran order": np.asfortranarray(big[:H, :W])}
        pipeline = forediff.CloudPipeline(num_points=H * W)
        for what, depth in converted.items():
            camera = forediff.Camera(depth, K)
            self.assertFalse(np.shares_memory(camera.depth, depth), what)
            self.assertTrue(camera.depth.flags.c_contiguous, what)
            expected = pipeline.run(forediff.Camera(np.ascontiguousarray(depth), K))
            assert_bitwise_equal(self, pipeline.run(camera), expected, what)

    def test_bottom_up_rows(self):
        depth, color = random_depth(8), random_color(9)
        pipeline = forediff.CloudPipeline(num_points=H * W, color=True)
        expected = pipeline.run(forediff.Camera(depth, K, pose(), color=color))
        flipped = forediff.Camera(depth[::-1].copy(), K, pose(), color=color[::-1].copy(), rows="bottom-up")
        self.assertEqual(flipped.rows, "bottom-up")
        assert_bitwise_equal(self, pipeline.run(flipped), expected, "rows bottom-up")

    def test_from_calibration(self):
        depth, color, camera_to_world = random_depth(10), random_color(11), pose()
        calibration = {"width": W, "height": H, "fx": K[0], "fy": K[1], "cx": K[2], "cy": K[3],
                       "camera_to_world": camera_to_world.reshape(-1).tolist(), "rows": "bottom-up",
                       "depth_unit": "metres", "crop_min": [-1, -1, -1], "crop_max": [1, 1, 2],
                       "crop_bounds": "strict"}
        pipeline = forediff.CloudPipeline(num_points=H * W, color=True, crop_min=calibration["crop_min"],
                                          crop_max=calibration["crop_max"])
        expected = pipeline.run(forediff.Camera(depth, K, camera_to_world, color=color, rows="bottom-up"))
        for given in (calibration, json.dumps(calibration)):
            camera = forediff.Camera.from_calibration(depth, color, given)
            self.assertIs(camera.depth, depth)
            self.assertEqual(camera.intrinsics, {"fx": K[0], "fy": K[1], "cx": K[2], "cy": K[3], "width": W,
                                                 "height": H})
            self.assertTrue(np.array_equal(camera.camera_to_world, camera_to_world))
            assert_bitwise_equal(self, pipeline.run(camera), expected, "from_calibration")
        self.assertFalse(forediff.Camera.from_calibration(depth, None, calibration).has_color)
        # Row orders per array (DP3's Adroit store: colour bottom-up, depth top-down).
        mixed = {k: v for k, v in calibration.items() if k != "rows"}
        mixed.update(image_rows="bottom-up", depth_rows="top-down")
        camera = forediff.Camera.from_calibration(depth[::-1].copy(), color, mixed)
        self.assertEqual((camera.rows, camera.depth_rows, camera.color_rows), (None, "top-down", "bottom-up"))
        assert_bitwise_equal(self, pipeline.run(camera), expected, "per-array rows")
        with self.assertRaises(forediff.Error) as caught:
            forediff.Camera.from_calibration(depth, color, {k: v for k, v in mixed.items() if k != "depth_rows"})
        self.assertIn("no 'depth_rows'", str(caught.exception))

    def test_intrinsics_as_a_dict(self):
        depth = random_depth(12)
        expected = forediff.CloudPipeline(num_points=H * W).run(forediff.Camera(depth, K))
        for intrinsics in ({"fx": K[0], "fy": K[1], "cx": K[2], "cy": K[3]},
                           {"fx": K[0], "fy": K[1], "cx": K[2], "cy": K[3], "width": W, "height": H},
                           np.array(K), list(K)):
            got = forediff.CloudPipeline(num_points=H * W).run(forediff.Camera(depth, intrinsics))
            assert_bitwise_equal(self, got, expected, str(intrinsics))

    def test_voxel_grid_merges_points(self):
        depth, color = random_depth(13, (12, 16), 0.5, 1.0), random_color(14, (12, 16))
        k, size = (60.0, 60.0, 7.5, 5.5), 0.02
        points = backproject(depth, k)
        keys = np.floor(points * (1 / size)).astype(np.int64)  # as the grid computes its keys
        unique, inverse = np.unique(keys, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        counts = np.bincount(inverse).astype(np.float64)
        values = np.concatenate([points, color.reshape(-1, 3)], axis=1)
        means = np.stack([np.bincount(inverse, values[:, c]) / counts for c in range(6)], axis=1)
        self.assertLess(len(unique), depth.size)  # the grid merges something
        pipeline = forediff.CloudPipeline(num_points=depth.size, color=True, voxel_size=size)
        cloud = pipeline.run(forediff.Camera(depth, k, color=color))
        self.assertEqual(pipeline.stats["sampled_from"], len(unique))
        self.assertEqual(pipeline.stats["padded"], depth.size - len(unique))
        got = cloud[:len(unique)].astype(np.float64)
        order_got, order_expected = np.lexsort(got[:, :3].T), np.lexsort(means[:, :3].T)
        self.assertTrue(np.allclose(got[order_got], means[order_expected], rtol=0, atol=1e-4))
        # One voxel holding every point: their mean.
        one = forediff.CloudPipeline(num_points=4, voxel_size=10.0).run(
            forediff.Camera(depth, k, pose((1, 0, 0), 0, (1, 1, 1))))
        self.assertTrue(np.allclose(one[0], (points + 1).mean(axis=0), rtol=0, atol=1e-5))
        self.assertTrue(np.array_equal(one[1:], np.zeros((3, 3), np.float32)))

    def test_two_cameras_fuse_in_list_order(self):
        a = forediff.Camera(random_depth(15), K, pose(), color=random_color(16))
        b = forediff.Camera(random_depth(17), K, pose((3, 1, 0), -1.0, (0, 0.5, 0)), color=random_color(18))
        n = H * W
        pipeline = forediff.CloudPipeline(num_points=2 * n + 5, color=True)
        fused = pipeline.run([a, b])
        self.assertEqual(pipeline.stats, {"measured": [n, n], "kept": [n, n], "sampled_from": 2 * n,
                                          "padded": 5})
        single = forediff.CloudPipeline(num_points=n, color=True)
        expected = np.concatenate([single.run(a), single.run(b), np.zeros((5, 6), np.float32)])
        assert_bitwise_equal(self, fused, expected, "[a, b]")
        assert_bitwise_equal(self, pipeline.run((b, a))[:2 * n],
                             np.concatenate([single.run(b), single.run(a)]), "(b, a)")
        # Sampled down, the fused cloud is farthest point sampling over the concatenation.
        assert_bitwise_equal(self, forediff.CloudPipeline(num_points=12, color=True).run([a, b]),
                             farthest_points(expected[:2 * n], 12), "sampled")

    def test_crop_box_depth_range_and_invalid_pixels(self):
        depth = np.full((H, W), 0.75, np.float32)
        depth[0, :3] = 0  # no measurement
        depth[1, 0] = 5.0  # beyond max_depth
        strict = forediff.CloudPipeline(num_points=64, crop_max=(1, 1, 0.75), empty_cloud_is_error=False)
        self.assertTrue(np.array_equal(strict.run(forediff.Camera(depth, K)), np.zeros((64, 3), np.float32)))
        self.assertEqual(strict.stats["kept"], [0])
        inclusive = forediff.CloudPipeline(num_points=64, crop_max=(1, 1, 0.75), crop_bounds="inclusive",
                                           max_depth=2.0)
        inclusive.run(forediff.Camera(depth, K))
        self.assertEqual(inclusive.stats, {"measured": [H * W - 4], "kept": [H * W - 4],
                                           "sampled_from": H * W - 4, "padded": 64 - H * W + 4})
        depth[2, 3] = np.nan
        skip = forediff.CloudPipeline(num_points=64, non_finite_depth="skip", min_depth=0.7)
        skip.run(forediff.Camera(depth, K))
        self.assertEqual(skip.stats["measured"], [H * W - 4])

    def test_thread_counts_give_the_same_bits(self):
        depth, color = random_depth(19, (160, 200)), random_color(20, (160, 200))
        camera = forediff.Camera(depth, (150.0, 150.0, 99.5, 79.5), pose(), color=color)
        one = forediff.CloudPipeline(num_points=256, color=True, voxel_size=0.01, threads=1)
        two = forediff.CloudPipeline(**one.options, threads=2)
        self.assertEqual((one.threads, two.threads), (1, 2))
        assert_bitwise_equal(self, two.run(camera), one.run(camera), "two threads")

    def test_options_and_properties(self):
        pipeline = forediff.CloudPipeline(num_points=64, color=True, crop_min=(-1, -2, -3), voxel_size=0.005,
                                          fps_seed=3, non_finite_depth="skip", empty_cloud_is_error=False)
        options = pipeline.options
        self.assertEqual(options["crop_min"], (-1.0, -2.0, -3.0))
        self.assertEqual(options["crop_max"], (float("inf"),) * 3)
        self.assertEqual((options["fps_seed"], options["non_finite_depth"]), (3, "skip"))
        self.assertEqual(forediff.CloudPipeline(**options).options, options)
        self.assertEqual((pipeline.num_points, pipeline.color, pipeline.channels), (64, True, 6))
        self.assertEqual(forediff.CloudPipeline().stats, {"measured": [], "kept": [], "sampled_from": 0,
                                                          "padded": 0})
        self.assertIn("num_points=64", repr(pipeline))
        camera = forediff.Camera(random_depth(21), K, pose(), color=random_color(22))
        self.assertEqual((camera.width, camera.height, camera.has_color, camera.rows),
                         (W, H, True, "top-down"))
        self.assertTrue(np.allclose(camera.camera_to_world, pose()))
        self.assertIn("6x4", repr(forediff.Camera(np.ones((4, 6), np.float32), K)))


def metaworld_assets():
    """MetaWorld's scene folder and None, or None and the reason there is none."""
    if ARGS.metaworld.upper() not in ("ON", "TRUE", "1", "YES"):
        return None, "forediff-demos was built without MetaWorld (MuJoCo and EGL were not found)"
    folder = os.environ.get("FOREDIFF_METAWORLD_ASSETS") or ARGS.metaworld_assets
    if not folder:
        return None, ("no MetaWorld assets folder (set FOREDIFF_METAWORLD_ASSETS to a MetaWorld checkout's "
                      "metaworld/envs/assets_v2)")
    if not os.path.isdir(os.path.join(folder, "sawyer_xyz")):
        return None, f"MetaWorld assets folder {folder} holds no sawyer_xyz scenes"
    return folder, None


class MetaWorldClouds(unittest.TestCase):
    """Every recorded frame of a MetaWorld demonstration, rebuilt from its depth and colour with the
    store's calibration, is the environment's cloud bit for bit."""

    @classmethod
    def setUpClass(cls):
        folder, reason = metaworld_assets()
        if reason:
            print(f"MetaWorldClouds skipped: {reason}", file=sys.stderr)
            raise unittest.SkipTest(reason)
        try:
            import zarr
        except ImportError:
            print("MetaWorldClouds skipped: zarr is not installed", file=sys.stderr)
            raise unittest.SkipTest("zarr is not installed")
        cls.store = scratch("metaworld.zarr")
        harness.run([ARGS.demos, "--task", "metaworld/reach", "--episodes", "1", "--points", "512",
                     "--assets", folder, "--out", cls.store])
        root = zarr.open(cls.store, mode="r")
        cls.calibration = dict(root.attrs["camera"])
        cls.depth, cls.img = root["data/depth"][:], root["data/img"][:]
        cls.recorded = root["data/point_cloud"][:]

    def test_every_frame_is_the_recorded_cloud(self):
        cal = self.calibration
        self.assertEqual(self.recorded.shape[1:], (512, 6))
        self.assertEqual(self.depth.shape[1:], (cal["height"], cal["width"]))
        self.assertEqual((self.depth.dtype, self.img.dtype), (np.float32, np.uint8))
        pipeline = forediff.CloudPipeline(num_points=512, color=True, crop_min=cal["crop_min"],
                                          crop_max=cal["crop_max"], crop_bounds=cal["crop_bounds"],
                                          empty_cloud_is_error=False)
        differing = []
        for t in range(len(self.depth)):
            camera = forediff.Camera.from_calibration(self.depth[t], self.img[t], cal)
            self.assertTrue(np.shares_memory(camera.depth, self.depth), "a stored frame is read in place")
            cloud = pipeline.run(camera)
            if not np.array_equal(cloud.view(np.uint32), self.recorded[t].view(np.uint32)):
                differing.append((t, float(np.abs(cloud - self.recorded[t]).max())))
        self.assertEqual(differing, [],
                         f"{len(differing)} of {len(self.depth)} frames differ (frame, largest difference)")
        self.assertGreater(len(self.depth), 0)


class Runner(unittest.TestCase):
    """observe + act give Policy.predict's actions on the same observation window and seed, as
    tests/test_deploy.cpp's GivesThePlannedPolicysActionsOnItsObservationWindow checks in C++."""

    @classmethod
    def setUpClass(cls):
        harness.make_demos()
        # ForeDiffusion on 6-channel clouds whose encoder reads xyz only (the runner gives zero rgb), DP3
        # reading rgb, and a low-dimensional DDPM policy (noise drawn at every step).
        cls.foresight = train("foresight", policy="foresight")
        cls.dp3_color = train("dp3_color", policy="dp3", use_pc_color=True)
        cls.lowdim = train("lowdim", policy="lowdim", noise_scheduler={"type": "ddpm"})
        cls.cameras = [forediff.Camera(random_depth(s), K, pose((1, s, 0), 0.3 * s),
                                       color=random_color(s + 50)) for s in range(3)]
        cls.states = [np.random.default_rng(s + 100).standard_normal(64).astype(np.float32) for s in range(3)]

    def predicted(self, checkpoint, clouds, states, seed, weights="f32"):
        """Policy.predict's action on the window (oldest first), the clouds padded with zero channels to
        the policy's own."""
        policy = forediff.Policy(checkpoint, weights=weights, threads=1)
        obs = {"agent_pos": np.stack(states)[None]}
        if clouds is not None:
            c = policy.point_cloud_channels
            obs["point_cloud"] = np.zeros((1, len(clouds), clouds[0].shape[0], c), np.float32)
            for t, cloud in enumerate(clouds):
                obs["point_cloud"][0, t, :, :cloud.shape[1]] = cloud
        return policy.predict(obs, seed=seed)["action"][0]

    def test_observe_and_act_give_the_policys_actions_on_the_window(self):
        for checkpoint, color in ((self.foresight, False), (self.dp3_color, True)):
            with self.subTest(checkpoint=os.path.basename(os.path.dirname(checkpoint))):
                runner = forediff.PolicyRunner(checkpoint, seed=11, threads=1)
                self.assertEqual((runner.num_points, runner.cloud_options["color"]), (harness.POINTS, color))
                state_dim = runner.state_dim
                states = [s[:state_dim] for s in self.states]
                runner.observe(self.cameras[0], states[0])
                runner.observe([self.cameras[1]], states[1])
                self.assertEqual(runner.observed, 2)
                got = runner.act()
                self.assertEqual((got.dtype, got.shape),
                                 (np.float32, (runner.n_action_steps, runner.action_dim)))
                pipeline = forediff.CloudPipeline(**runner.cloud_options)
                clouds = [pipeline.run(c) for c in self.cameras[:2]]
                assert_bitwise_equal(self, got, self.predicted(checkpoint, clouds, states[:2], 11), "act")
                self.assertEqual(runner.stats, pipeline.stats)
                self.assertGreater(runner.last_act_ms, 0)
                self.assertGreater(runner.last_observe_ms, 0)

    def test_the_first_observation_fills_the_window(self):
        runner = forediff.PolicyRunner(self.foresight, seed=3, threads=1)
        state = self.states[0][:runner.state_dim]
        runner.observe(self.cameras[2], state)
        cloud = forediff.CloudPipeline(**runner.cloud_options).run(self.cameras[2])
        assert_bitwise_equal(self, runner.act(), self.predicted(self.foresight, [cloud] * 2, [state] * 2, 3),
                             "one observation")
        runner.reset()
        self.assertEqual(runner.observed, 0)
        with self.assertRaises(forediff.Error):
            runner.act()

    def test_observe_cloud(self):
        runner = forediff.PolicyRunner(forediff.Policy(self.foresight), seed=5, threads=1)
        rng = np.random.default_rng(0)
        clouds = [rng.standard_normal((harness.POINTS, 6), dtype=np.float32) for _ in range(2)]
        states = [s[:runner.state_dim] for s in self.states[:2]]
        for cloud, state in zip(clouds, states):
            runner.observe_cloud(cloud, state)
        assert_bitwise_equal(self, runner.act(), self.predicted(self.foresight, clouds, states, 5),
                             "observe_cloud")

    def test_a_policy_without_point_clouds(self):
        runner = forediff.PolicyRunner(self.lowdim, seed=2, threads=1)
        self.assertEqual((runner.uses_point_cloud, runner.num_points, runner.point_cloud_channels,
                          runner.cloud_options, runner.stats), (False, None, None, None, None))
        states = [s[:runner.state_dim] for s in self.states[:2]]
        runner.observe(None, states[0])
        runner.observe([], states[1])
        assert_bitwise_equal(self, runner.act(), self.predicted(self.lowdim, None, states, 2), "lowdim")

    def test_the_noise_stream_runs_on_and_reproduces(self):
        def actions(**settings):
            runner = forediff.PolicyRunner(self.foresight, seed=8, **settings)
            out = []
            for t in range(3):
                runner.observe(self.cameras[t], self.states[t][:runner.state_dim])
                out.append(runner.act())
            return out
        first, again = actions(threads=1), actions(threads=2)
        self.assertFalse(np.array_equal(first[0], first[1]))
        for a, b in zip(first, again):
            assert_bitwise_equal(self, b, a, "same seed, two threads")

    def test_other_weight_types_and_a_shared_policy(self):
        for weights in ("bf16", "f32"):
            runner = forediff.PolicyRunner(forediff.Policy(self.dp3_color, weights="zoo"), weights=weights,
                                           seed=4, threads=1)
            self.assertEqual((runner.weights, runner.checkpoint), (weights, self.dp3_color))
            runner.observe(self.cameras[0], self.states[0][:runner.state_dim])
            cloud = forediff.CloudPipeline(**runner.cloud_options).run(self.cameras[0])
            expected = self.predicted(self.dp3_color, [cloud] * 2, [self.states[0][:runner.state_dim]] * 2, 4,
                                      weights)
            assert_bitwise_equal(self, runner.act(), expected, weights)

    def test_cloud_options(self):
        pipeline = forediff.CloudPipeline(num_points=16, crop_max=(10, 10, 10), voxel_size=0.001)
        from_pipeline = forediff.PolicyRunner(self.foresight, cloud=pipeline, threads=1)
        self.assertEqual((from_pipeline.num_points, from_pipeline.cloud_options["voxel_size"]), (16, 0.001))
        # Keyword arguments override the dict's; color follows the policy whatever is asked.
        runner = forediff.PolicyRunner(self.dp3_color, num_points=20, threads=1,
                                       cloud={"num_points": 24, "fps_seed": 1, "color": False})
        options = runner.cloud_options
        self.assertEqual((options["num_points"], options["fps_seed"], options["color"]), (20, 1, True))
        self.assertEqual((runner.point_cloud_channels, runner.n_obs_steps, runner.horizon), (6, 2, 8))
        self.assertEqual((runner.policy_kind, runner.seed, runner.threads), ("dp3", 0, 1))
        self.assertEqual(runner.num_inference_steps, harness.TINY_POLICY["num_inference_steps"])
        self.assertTrue(runner.kernels)
        self.assertIn("dp3", repr(runner))


class DeployErrors(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        harness.make_demos()
        cls.checkpoint = train("foresight", policy="foresight")
        cls.lowdim = train("lowdim", policy="lowdim")
        cls.depth = random_depth(0)

    def expect_error(self, needle, call):
        with self.assertRaises(forediff.Error) as caught:
            call()
        self.assertIsInstance(caught.exception, ValueError)
        self.assertIn(needle, str(caught.exception))

    def test_bad_depth_and_color(self):
        d = self.depth
        self.expect_error("2-D array [H, W], got shape (6, 8, 1)", lambda: forediff.Camera(d[..., None], K))
        self.expect_error("2-D array", lambda: forediff.Camera(d[0], K))
        self.expect_error("is empty", lambda: forediff.Camera(d[:0], K))
        self.expect_error("dtype int32", lambda: forediff.Camera(d.astype(np.int32), K))
        self.expect_error("dtype bool", lambda: forediff.Camera(d > 0, K))
        self.expect_error("depth is not an array", lambda: forediff.Camera("depth", K))
        rgb = random_color(1)
        self.expect_error("[H, W, 3] (RGB), got shape (6, 8, 4)",
                          lambda: forediff.Camera(d, K, color=np.zeros((H, W, 4), np.uint8)))
        self.expect_error("[H, W, 3] (RGB), got shape (6, 8)",
                          lambda: forediff.Camera(d, K, color=rgb[..., 0]))
        self.expect_error("dtype float32; expected uint8",
                          lambda: forediff.Camera(d, K, color=rgb.astype(np.float32)))
        self.expect_error("register colour to depth", lambda: forediff.Camera(d, K, color=rgb[:-1]))
        self.expect_error("depth_scale", lambda: forediff.Camera(d.astype(np.uint16), K, depth_scale=0))

    def test_bad_calibration(self):
        d = self.depth
        self.expect_error("(fx, fy, cx, cy)", lambda: forediff.Camera(d, K[:3]))
        self.expect_error("(fx, fy, cx, cy)", lambda: forediff.Camera(d, K + (1.0,)))
        self.expect_error("(fx, fy, cx, cy)", lambda: forediff.Camera(d, "fx"))
        self.expect_error("no 'cy'", lambda: forediff.Camera(d, {"fx": 1, "fy": 1, "cx": 0}))
        with_k1 = dict(zip(("fx", "fy", "cx", "cy", "k1"), K + (0,)))
        self.expect_error("unknown key 'k1'", lambda: forediff.Camera(d, with_k1))
        self.expect_error("image width of 640",
                          lambda: forediff.Camera(d, dict(zip(("fx", "fy", "cx", "cy"), K), width=640)))
        self.expect_error("focal lengths", lambda: forediff.Camera(d, (0, 1, 2, 3)))
        self.expect_error("4x4 matrix", lambda: forediff.Camera(d, K, np.eye(4)[:3]))
        self.expect_error("4x4 matrix", lambda: forediff.Camera(d, K, np.eye(3)))
        self.expect_error("4x4 matrix", lambda: forediff.Camera(d, K, "identity"))
        self.expect_error("last row must be 0 0 0 1", lambda: forediff.Camera(d, K, 2 * np.eye(4)))
        skewed = np.eye(4)
        skewed[0, 1] = 0.5
        self.expect_error("not orthonormal", lambda: forediff.Camera(d, K, skewed))
        self.expect_error("reflection", lambda: forediff.Camera(d, K, np.diag([1.0, 1.0, -1.0, 1.0])))
        self.expect_error("\"top-down\", \"bottom-up\"", lambda: forediff.Camera(d, K, rows="up"))
        good = {"width": W, "height": H, "fx": 1, "fy": 1, "cx": 0, "cy": 0, "rows": "top-down",
                "camera_to_world": np.eye(4).ravel().tolist(), "crop_min": [0, 0, 0], "crop_max": [1, 1, 1]}
        self.expect_error("no 'rows'", lambda: forediff.Camera.from_calibration(
            d, None, {k: v for k, v in good.items() if k != "rows"}))
        self.expect_error("but the intrinsics are for 8x6",
                          lambda: forediff.Camera.from_calibration(d[:, :4], None, good))
        self.expect_error("not plain JSON", lambda: forediff.Camera.from_calibration(
            d, None, dict(good, fx=np.float32(1))))
        self.expect_error("not valid JSON", lambda: forediff.Camera.from_calibration(d, None, "{"))
        self.expect_error("must be a dict", lambda: forediff.Camera.from_calibration(d, None, 3))

    def test_bad_pipeline_options(self):
        self.expect_error("num_points must be >= 1", lambda: forediff.CloudPipeline(num_points=0))
        self.expect_error("num_points must be an integer", lambda: forediff.CloudPipeline(num_points=1.5))
        self.expect_error("color must be True or False", lambda: forediff.CloudPipeline(color="yes"))
        self.expect_error("needs min < max",
                          lambda: forediff.CloudPipeline(crop_min=(0, 0, 1), crop_max=(1, 1, 1)))
        self.expect_error("3 numbers", lambda: forediff.CloudPipeline(crop_min=(0, 0)))
        self.expect_error("\"strict\", \"inclusive\"", lambda: forediff.CloudPipeline(crop_bounds="open"))
        self.expect_error("depth range", lambda: forediff.CloudPipeline(min_depth=2, max_depth=1))
        self.expect_error("voxel_size", lambda: forediff.CloudPipeline(voxel_size=-1))
        self.expect_error("fps_seed must be non-negative", lambda: forediff.CloudPipeline(fps_seed=-1))
        self.expect_error("\"error\", \"skip\"", lambda: forediff.CloudPipeline(non_finite_depth="ignore"))
        self.expect_error("threads", lambda: forediff.CloudPipeline(threads=-1))

    def test_bad_runs(self):
        camera = forediff.Camera(self.depth, K)
        pipeline = forediff.CloudPipeline(num_points=8)
        self.expect_error("no camera frames", lambda: pipeline.run([]))
        self.expect_error("cameras[1] is not a forediff.Camera (got int)", lambda: pipeline.run([camera, 3]))
        self.expect_error("cameras must be a forediff.Camera", lambda: pipeline.run(3))
        self.expect_error("has no colour image", lambda: forediff.CloudPipeline(color=True).run(camera))
        nan = self.depth.copy()
        nan[2, 3] = np.nan
        self.expect_error("depth at row 2, column 3 is not finite",
                          lambda: pipeline.run(forediff.Camera(nan, K)))
        self.expect_error("the cloud is empty (camera 0: 48 of 48 pixels with depth in range, 0 inside",
                          lambda: forediff.CloudPipeline(crop_min=(5, 5, 5), crop_max=(6, 6, 6)).run(camera))
        self.expect_error("of 48 pixels with depth in range",
                          lambda: pipeline.run(forediff.Camera(np.zeros((H, W), np.float32), K)))
        self.assertEqual(pipeline.run(camera).shape, (8, 3))  # still usable after errors

    def test_bad_runners(self):
        runner = forediff.PolicyRunner(self.checkpoint, threads=1)
        camera = forediff.Camera(self.depth, K)
        state = np.zeros(runner.state_dim, np.float32)
        self.expect_error("no observation yet", runner.act)
        self.expect_error("the state has 3 values", lambda: runner.observe(camera, state[:3]))
        self.expect_error(f"1-D array [state_dim], got shape (1, {runner.state_dim})",
                          lambda: runner.observe(camera, state[None]))
        self.expect_error("dtype int64", lambda: runner.observe(camera, state.astype(np.int64)))
        nan = state.copy()
        nan[1] = np.nan
        self.expect_error("state value 1 is nan", lambda: runner.observe(camera, nan))
        self.expect_error("no camera frames", lambda: runner.observe([], state))
        self.expect_error("cloud [32, 3] must be [32, 6]",
                          lambda: runner.observe_cloud(np.zeros((32, 3), np.float32), state))
        bad = np.zeros((32, 6), np.float32)
        bad[0, 0] = np.inf
        self.expect_error("non-finite", lambda: runner.observe_cloud(bad, state))
        self.assertEqual(runner.observed, 0)
        runner.observe(camera, state)
        # Still usable after errors.
        self.assertEqual(runner.act().shape, (runner.n_action_steps, runner.action_dim))
        lowdim = forediff.PolicyRunner(self.lowdim, threads=1)
        self.expect_error("takes no point cloud", lambda: lowdim.observe_cloud(bad, state[:lowdim.state_dim]))

    def test_bad_runner_settings(self):
        self.expect_error("module forward", lambda: forediff.PolicyRunner(self.checkpoint, weights="zoo"))
        runner = forediff.PolicyRunner
        self.expect_error("expected f32, bf16", lambda: runner(self.checkpoint, weights="int4"))
        self.expect_error("unknown cloud option 'points'", lambda: runner(self.checkpoint, points=3))
        self.expect_error("unknown cloud option 'x'", lambda: runner(self.checkpoint, cloud={"x": 1}))
        self.expect_error("cloud must be a forediff.CloudPipeline or a dict",
                          lambda: forediff.PolicyRunner(self.checkpoint, cloud=[1]))
        self.expect_error("num_points must be >= 1", lambda: runner(self.checkpoint, num_points=0))
        self.expect_error("does_not_exist", lambda: runner(scratch("does_not_exist.safetensors")))
        self.expect_error("a forediff.Policy or a checkpoint path", lambda: forediff.PolicyRunner(3))
        self.expect_error("threads", lambda: forediff.PolicyRunner(self.checkpoint, threads=-1))
        self.expect_error("seed", lambda: forediff.PolicyRunner(self.checkpoint, seed=-1))


if __name__ == "__main__":
    unittest.main(argv=[sys.argv[0], "-v"] + UNITTEST_ARGV)
