"""What the binding test scripts share: their command line, a scratch folder, forediff's tools, small
policies that forediff-demos + forediff-train make in seconds, and bitwise comparison.

A script calls parse_args(__doc__) first; the tools and folders it names are then harness.ARGS."""
import argparse
import json
import os
import shutil
import subprocess
import sys

import numpy as np

ARGS = None
POINTS = 32
TINY_POLICY = {"horizon": 8, "n_obs_steps": 2, "n_action_steps": 4, "encoder_output_dim": 16,
               "state_mlp_size": [16], "down_dims": [16, 32], "kernel_size": 3, "n_groups": 4,
               "diffusion_step_embed_dim": 8, "num_inference_steps": 3}


def parse_args(doc, extra=()):
    """--source, --scratch and the three tools, plus `extra` ((flag, argparse keywords) pairs); returns
    (ARGS, the arguments left for unittest). Puts tests/reference (golden.py) on sys.path."""
    global ARGS
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    for flag in ("--source", "--scratch", "--infer", "--demos", "--train"):
        parser.add_argument(flag, required=True)
    for flag, settings in extra:
        parser.add_argument(flag, **settings)
    ARGS, rest = parser.parse_known_args()
    sys.path.insert(0, os.path.join(ARGS.source, "tests", "reference"))
    return ARGS, rest


def scratch(name):
    return os.path.join(ARGS.scratch, name)


def fresh_scratch():
    shutil.rmtree(ARGS.scratch, ignore_errors=True)
    os.makedirs(ARGS.scratch)


def run(argv):
    p = subprocess.run(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, universal_newlines=True)
    if p.returncode != 0:
        raise AssertionError(f"{' '.join(argv)} exited {p.returncode}:\n{p.stdout}")
    return p.stdout


def make_demos():
    """Two demonstrations of the reach task with POINTS-point clouds, in scratch("demos.zarr")."""
    run([ARGS.demos, "--task", "reach", "--episodes", "2", "--points", str(POINTS),
         "--out", scratch("demos.zarr")])


def train(name, **policy):
    """A checkpoint of two training steps on scratch("demos.zarr") (the weights barely move from their
    initialisation; the normaliser is fitted on the data)."""
    config = {"policy": dict(TINY_POLICY, **policy),
              "training": {"seed": 1, "batch_size": 8, "num_epochs": 1, "max_steps": 2, "val_ratio": 0.0,
                           "checkpoint_every_epochs": 100000, "val_every_epochs": 100000},
              "data": {"num_points": POINTS}}
    with open(scratch(name + ".json"), "w") as f:
        json.dump(config, f)
    run([ARGS.train, "--config", scratch(name + ".json"), "--data", scratch("demos.zarr"),
         "--out", scratch(name), "--threads", "1"])
    return os.path.join(scratch(name), "checkpoint.safetensors")


def assert_bitwise_equal(test, got, expected, what):
    test.assertEqual(got.dtype, np.float32, what)
    test.assertEqual(got.shape, expected.shape, what)
    test.assertTrue(np.array_equal(got.view(np.uint32), expected.astype(np.float32).view(np.uint32)),
                    f"{what}: largest difference {np.abs(got - expected).max()}")
