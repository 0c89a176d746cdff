#!/usr/bin/python3
"""Exports a DP3, ForeDiffusion, FlowPolicy, ManiCM or SDM Policy training checkpoint to a forediff policy
checkpoint.

Input: the .ckpt a DP3 / ForeDiffusion / FlowPolicy / ManiCM / SDM workspace writes, torch.save(payload, f, pickle_module=dill)
with payload = {'cfg': the hydra/OmegaConf config, 'state_dicts': {'model', 'ema_model', 'optimizer'},
'pickles': {...}}. Output: one forediff policy checkpoint (docs/checkpoint_format.md), a safetensors
file with every tensor under its PyTorch name as F32, and __metadata__ {format: forediff-policy/1,
config: JSON}.

    export_pytorch_checkpoint.py latest.ckpt policy.safetensors            # EMA weights
    export_pytorch_checkpoint.py latest.ckpt policy.safetensors --no-ema   # the trained model's weights

The config may be an OmegaConf DictConfig (then omegaconf must be importable to unpickle it), a plain
dict, or any object with item or attribute access; ${a.b} interpolations left in plain dicts are
resolved against the config root. Modules the release builds but never runs (model.decs.*,
model.pose_predictor.*) and DP3's empty `_dummy_variable` parameters are reported and dropped; FlowPolicy's
unused model.var_est.* head is kept (the config's flow.var_est_hidden_dim records its width). FlowPolicy
executes action_pred[:, n_obs_steps-1 : n_obs_steps-1+n_action_steps], which a horizon of 4 cuts to 3
steps: the exported n_action_steps is the number of steps actually executed (FlowPolicy, ManiCM). A
ManiCM checkpoint (DP3's policy class with use_consistency_model true) exports the distilled student,
state_dicts['model'], by default: train_cm.py never updates its ema_model. So does an SDM checkpoint
(a config with optimizer_generator): its model holds the generator; it exports with the one-step sampler
(--sdm-sampler ddim writes the shipped config's 10-step DDIM rollouts instead).
Anything the C++ side needs and the checkpoint lacks is an error naming the key.
"""
import argparse
import json
import os
import re
import struct
import sys
import tempfile
import zlib

FORMAT = "forediff-policy/1"
# Tensors under these prefixes belong to modules the released ForeDiffusion code builds but never calls.
UNUSED_PREFIXES = ("model.decs.", "model.pose_predictor.")
NORMALIZER_FIELDS = ("action", "agent_pos", "point_cloud")
NORMALIZER_MEMBERS = ("scale", "offset", "input_stats.min", "input_stats.max", "input_stats.mean",
                      "input_stats.std")


class ExportError(Exception):
    pass


# ---------------------------------------------------------------- config access

_PRIMITIVES = (str, int, float, bool, type(None))


def to_plain(obj, depth=0):
    """A config object (dict, OmegaConf DictConfig/ListConfig, namespace, ...) as plain dicts and lists."""
    if depth > 64:
        raise ExportError("config: nesting deeper than 64 levels")
    if isinstance(obj, _PRIMITIVES):
        return obj
    if isinstance(obj, dict):
        return {str(k): to_plain(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v, depth + 1) for v in obj]
    keys = getattr(obj, "keys", None)
    if callable(keys):  # mapping-like (DictConfig): item access resolves interpolations
        return {str(k): to_plain(obj[k], depth + 1) for k in keys()}
    if hasattr(obj, "__len__") and hasattr(obj, "__getitem__"):  # sequence-like (ListConfig)
        return [to_plain(obj[i], depth + 1) for i in range(len(obj))]
    if hasattr(obj, "__dict__"):
        return {str(k): to_plain(v, depth + 1) for k, v in vars(obj).items() if not k.startswith("_")}
    if hasattr(obj, "item"):  # numpy / torch scalars
        return obj.item()
    raise ExportError(f"config: cannot convert a {type(obj).__name__} to plain data")


_INTERPOLATION = re.compile(r"^\$\{([A-Za-z0-9_.]+)\}$")


def lookup(root, dotted):
    node = root
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return None, False
        node = node[part]
    return node, True


def resolve(node, root, depth=0):
    """Replaces whole-string ${a.b} references by the value they name (OmegaConf's plain interpolation)."""
    if depth > 32:
        raise ExportError("config: interpolation cycle")
    if isinstance(node, dict):
        return {k: resolve(v, root, depth) for k, v in node.items()}
    if isinstance(node, list):
        return [resolve(v, root, depth) for v in node]
    if isinstance(node, str):
        m = _INTERPOLATION.match(node.strip())
        if m:
            value, found = lookup(root, m.group(1))
            if found:
                return resolve(value, root, depth + 1)
    return node


class Cfg:
    """Read access to the plain config with error messages that name the dotted key."""

    def __init__(self, root):
        self.root = root

    def get(self, *paths, default=None, required=True, kind=None):
        for path in paths:
            value, found = lookup(self.root, path)
            if found and value is not None:
                return self.check(path, value, kind)
        if required:
            raise ExportError(f"config: missing key {' or '.join('cfg.' + p for p in paths)}")
        return default

    @staticmethod
    def check(path, value, kind):
        if kind is None:
            return value
        if kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise ExportError(f"config: cfg.{path} must be an integer, got {value!r}")
        elif kind == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ExportError(f"config: cfg.{path} must be a number, got {value!r}")
            value = float(value)
        elif kind == "bool":
            if not isinstance(value, bool):
                raise ExportError(f"config: cfg.{path} must be true or false, got {value!r}")
        elif kind == "str":
            if not isinstance(value, str):
                raise ExportError(f"config: cfg.{path} must be a string, got {value!r}")
        elif kind == "int_list":
            if not isinstance(value, list) or not value or not all(
                    isinstance(v, int) and not isinstance(v, bool) for v in value):
                raise ExportError(f"config: cfg.{path} must be a non-empty list of integers, got {value!r}")
        return value


# ---------------------------------------------------------------- config translation

def detect_policy(cfg, override):
    if override:
        return override
    target = str(cfg.get("policy._target_", default="", required=False))
    name = str(cfg.get("name", default="", required=False))
    text = (target + " " + name).lower()
    if "foresight" in text or "forediffusion" in text or target.endswith(".FD"):
        return "foresight"
    if cfg.get("optimizer_generator", default=None, required=False) is not None:
        return "sdm"
    if cfg.get("use_consistency_model", default=False, required=False, kind="bool"):
        return "manicm"
    if "flowpolicy" in text or "flow_policy" in text:
        return "flowpolicy"
    if "dp3" in text:
        return "dp3"
    raise ExportError(f"config: cannot tell the policy from cfg.policy._target_ = {target!r} and cfg.name = "
                      f"{name!r}; pass --policy dp3, foresight, flowpolicy, manicm or sdm")


def first_dim(cfg, path):
    shape = cfg.get(*[p + ".shape" for p in path], kind="int_list")
    return shape[0]


def translate_config(cfg, args):
    """DP3 / ForeDiffusion hydra config -> the forediff policy config (PolicyConfig::to_json's keys)."""
    p = "policy."
    policy = detect_policy(cfg, args.policy)
    meta_roots = ["policy.shape_meta", "shape_meta", "task.shape_meta"]
    out = {
        "policy": policy,
        "horizon": cfg.get(p + "horizon", "horizon", kind="int"),
        "n_obs_steps": cfg.get(p + "n_obs_steps", "n_obs_steps", kind="int"),
        "n_action_steps": cfg.get(p + "n_action_steps", "n_action_steps", kind="int"),
        "action_dim": first_dim(cfg, [m + ".action" for m in meta_roots]),
        "state_dim": first_dim(cfg, [m + ".obs.agent_pos" for m in meta_roots]),
        "use_pc_color": cfg.get(p + "use_pc_color", default=False, required=False, kind="bool"),
        "encoder_output_dim": cfg.get(p + "encoder_output_dim", kind="int"),
        # DP3Encoder's default; the yaml files do not set it.
        "state_mlp_size": cfg.get(p + "state_mlp_size", default=[64, 64], required=False, kind="int_list"),
        "down_dims": cfg.get(p + "down_dims", kind="int_list"),
        "kernel_size": cfg.get(p + "kernel_size", kind="int"),
        "n_groups": cfg.get(p + "n_groups", kind="int"),
        "diffusion_step_embed_dim": cfg.get(p + "diffusion_step_embed_dim", kind="int"),
    }
    condition_type = cfg.get(p + "condition_type", default="film", required=False, kind="str")
    if condition_type not in ("film", "add"):
        raise ExportError(f"config: cfg.policy.condition_type {condition_type!r} is not supported "
                          "(forediff has film and add)")
    out["cond_predict_scale"] = condition_type == "film"
    for stage in ("down", "mid", "up"):
        key = f"{p}use_{stage}_condition"
        if not cfg.get(key, default=True, required=False, kind="bool"):
            raise ExportError(f"config: cfg.{key} is false; forediff conditions every U-Net stage")
    if not cfg.get(p + "obs_as_global_cond", "obs_as_global_cond", default=True, required=False, kind="bool"):
        raise ExportError("config: obs_as_global_cond is false; forediff conditions on the global feature only")

    if policy == "flowpolicy":
        out.update(translate_flow(cfg, out))
        return out
    out["num_inference_steps"] = cfg.get(p + "num_inference_steps", kind="int")
    ns = p + "noise_scheduler."
    target = str(cfg.get(ns + "_target_", default="", required=False))
    if "DDPM" in target:
        stype = "ddpm"
    elif "DDIM" in target or not target:
        stype = "ddim"
    else:
        raise ExportError(f"config: cfg.policy.noise_scheduler._target_ {target!r} is not a DDIM or DDPM scheduler")
    sched = {
        "type": stype,
        "num_train_timesteps": cfg.get(ns + "num_train_timesteps", kind="int"),
        "beta_schedule": cfg.get(ns + "beta_schedule", kind="str"),
        "beta_start": cfg.get(ns + "beta_start", kind="float"),
        "beta_end": cfg.get(ns + "beta_end", kind="float"),
        "clip_sample": cfg.get(ns + "clip_sample", kind="bool"),
        "set_alpha_to_one": cfg.get(ns + "set_alpha_to_one", default=True, required=stype == "ddim", kind="bool"),
        "steps_offset": cfg.get(ns + "steps_offset", default=0, required=False, kind="int"),
        "prediction_type": cfg.get(ns + "prediction_type", kind="str"),
        # The diffusers version DP3 and ForeDiffusion pin (0.11.1) used the legacy DDIM direction term.
        "legacy_sample_direction": not args.corrected_sampler,
    }
    if stype == "ddpm":
        sched["variance_type"] = cfg.get(ns + "variance_type", default="fixed_small", required=False, kind="str")
    out["noise_scheduler"] = sched
    if policy == "sdm":
        # train_sdm.py queries the generator at the timestep num_train_timesteps; its rollouts run the DDIM.
        one_step = args.sdm_sampler == "one_step"
        out["generator"] = "score_distilled"
        out["num_inference_steps"] = 1 if one_step else out["num_inference_steps"]
        out["n_action_steps"] = executed_steps(out)
        out["score_distillation"] = {
            "generator_timestep": sched["num_train_timesteps"], "solver_steps": 10, "generator_every_epochs": 5,
            "sampler": args.sdm_sampler, "detach_fake_score_target": False, "isolate_generator_gradients": False,
        }
    if policy == "manicm":
        # policy/dp3.py samples the distilled student with its LCMScheduler for num_inference_timesteps steps.
        out["generator"] = "consistency"
        out["num_inference_steps"] = cfg.get(p + "num_inference_timesteps", default=1, required=False, kind="int")
        out["n_action_steps"] = executed_steps(out)
        out["consistency"] = {
            "solver_steps": 10, "timestep_scaling": 10.0, "sigma_data": 0.5, "solver_noise": "model_output",
            "original_inference_steps": cfg.get(p + "scheduler.original_inference_steps", default=50,
                                                required=False, kind="int"),
            "target_ema_decay": cfg.get("training.ema_decay", default=0.95, required=False, kind="float"),
        }

    if policy == "foresight":
        out["foresight"] = {
            "injection": args.injection,
            "beta": cfg.get(p + "beta", default=0.1, required=False, kind="float"),
            "beta_schedule": "fixed",
            "beta_start": 0.01,
            "ramp_epochs": 1000.0,
            "detach_target": False,
        }
    return out


# FlowPolicy's consistency flow matching constants: flowpolicy.py's defaults, used when the config's
# Conditional_ConsistencyFM block is absent (it is commented out in the released flowpolicy.yaml).
FLOW_DEFAULTS = {"eps": 1e-2, "num_segments": 2, "boundary": 1, "delta": 1e-2, "alpha": 1e-5,
                 "num_inference_step": 1}


def executed_steps(out):
    """action_pred[:, n_obs_steps-1 : n_obs_steps-1+n_action_steps], which the horizon may cut short."""
    executed = min(out["n_action_steps"], out["horizon"] - out["n_obs_steps"] + 1)
    if executed < 1:
        raise ExportError(f"config: horizon {out['horizon']} leaves no action step after {out['n_obs_steps']} "
                          "observed ones")
    return executed


def translate_flow(cfg, out):
    """FlowPolicy's generator keys: the flow section, its step count and the executed action steps."""
    c = "policy.Conditional_ConsistencyFM."
    kinds = {"eps": "float", "num_segments": "int", "boundary": "float", "delta": "float", "alpha": "float",
             "num_inference_step": "int"}
    v = {k: cfg.get(c + k, default=d, required=False, kind=kinds[k]) for k, d in FLOW_DEFAULTS.items()}
    return {
        "n_action_steps": executed_steps(out),
        "generator": "flow",
        "num_inference_steps": v["num_inference_step"],
        "flow": {"eps": v["eps"], "num_segments": v["num_segments"], "boundary": float(v["boundary"]),
                 "delta": v["delta"], "alpha": v["alpha"], "time_scale": 99.0,
                 # flowpolicy.py differentiates both branches of the loss (no stop-gradient on v_r)
                 "stop_gradient": False, "var_est_hidden_dim": 0},
    }


def record_var_est(tensors, config):
    """The width of FlowPolicy's unused var_est head, read from its first layer (0 when absent)."""
    w = tensors.get("model.var_est.0.weight")
    if config["policy"] == "flowpolicy" and w is not None:
        config["flow"]["var_est_hidden_dim"] = int(w.shape[0])


# ---------------------------------------------------------------- tensors

def select_weights(ckpt, use_ema):
    if not isinstance(ckpt, dict) or "state_dicts" not in ckpt:
        keys = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ExportError(f"checkpoint: expected a dict with 'state_dicts' (a DP3 workspace checkpoint), got {keys}")
    sds = ckpt["state_dicts"]
    name = "ema_model" if use_ema else "model"
    if name not in sds:
        hint = "; pass --no-ema to export the model weights" if use_ema else ""
        raise ExportError(f"checkpoint: no state_dicts['{name}'] (has: {', '.join(sorted(sds))}){hint}")
    return name, sds[name]


def split_tensors(state_dict):
    """-> (kept {name: float32 numpy}, dropped [names])."""
    import torch

    kept, dropped = {}, []
    for name, value in state_dict.items():
        if not torch.is_tensor(value):
            raise ExportError(f"state dict: '{name}' is a {type(value).__name__}, not a tensor")
        if name.startswith(UNUSED_PREFIXES) or (name.split(".")[-1] == "_dummy_variable" and value.numel() == 0):
            dropped.append(name)
            continue
        if not value.is_floating_point():
            raise ExportError(f"state dict: '{name}' has dtype {value.dtype}; policy tensors are floating point")
        kept[name] = value.detach().to("cpu", torch.float32).contiguous().numpy()
    return kept, dropped


def check_tensors(tensors, config):
    """The keys the C++ policy cannot do without, and shapes that tie the weights to the config."""
    missing = []
    fields = NORMALIZER_FIELDS if config["policy"] != "lowdim" else ("action", "agent_pos")
    for field in fields:
        for member in NORMALIZER_MEMBERS:
            key = f"normalizer.params_dict.{field}.{member}"
            if key not in tensors:
                missing.append(key)
    for prefix in ("obs_encoder.", "model."):
        if not any(k.startswith(prefix) for k in tensors):
            missing.append(prefix + "*")
    if config["policy"] == "foresight" and not any(k.startswith("model.feature_predictor.") for k in tensors):
        missing.append("model.feature_predictor.*")
    if missing:
        raise ExportError("state dict: missing tensors: " + ", ".join(missing))

    da, d0, k = config["action_dim"], config["down_dims"][0], config["kernel_size"]
    dsed = config["diffusion_step_embed_dim"]
    expect = {
        "model.final_conv.1.weight": [da, d0, 1],
        "model.down_modules.0.0.blocks.0.block.0.weight": [d0, da, k],
        "model.diffusion_step_encoder.1.weight": [4 * dsed, dsed],
        "normalizer.params_dict.action.scale": [da],
        "normalizer.params_dict.agent_pos.scale": [config["state_dim"]],
        "obs_encoder.extractor.final_projection.0.weight": None,
    }
    for key, shape in expect.items():
        if key not in tensors:
            raise ExportError(f"state dict: missing tensor '{key}'")
        if shape is not None and list(tensors[key].shape) != shape:
            raise ExportError(f"state dict: '{key}' has shape {list(tensors[key].shape)} but the config implies "
                              f"{shape}; check the config's shape_meta / down_dims / kernel_size")
    enc = tensors["obs_encoder.extractor.final_projection.0.weight"].shape[0]
    if enc != config["encoder_output_dim"]:
        raise ExportError(f"state dict: obs_encoder output size {enc} differs from cfg.policy.encoder_output_dim "
                          f"{config['encoder_output_dim']}")


def write_safetensors(path, tensors, metadata):
    """Writes F32 tensors, names sorted, header padded to 8 bytes; atomically (temp file + rename)."""
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        data = tensors[name].astype("<f4", copy=False).tobytes()
        header[name] = {"dtype": "F32", "shape": list(tensors[name].shape), "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    # forediff's integrity record: the CRC-32 of the data buffer, which the loader verifies.
    crc = 0
    for b in blobs:
        crc = zlib.crc32(b, crc)
    header["__metadata__"] = dict(metadata, **{"forediff.data_crc32": f"{crc:08x}"})
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * ((8 - len(text) % 8) % 8)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".export-", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(struct.pack("<Q", len(text)))
            f.write(text)
            for b in blobs:
                f.write(b)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------- main

def load_checkpoint(path):
    import torch
    try:
        import dill
    except ImportError as e:
        raise ExportError("python module 'dill' is needed to read DP3 checkpoints (they are saved with "
                          "pickle_module=dill)") from e
    try:
        return torch.load(path, map_location="cpu", pickle_module=dill)
    except ModuleNotFoundError as e:
        raise ExportError(f"reading {path}: the checkpoint pickles objects from the python module '{e.name}', "
                          "which is not installed (DP3's cfg is an OmegaConf object: install omegaconf)") from e
    except FileNotFoundError as e:
        raise ExportError(f"no such checkpoint: {path}") from e
    except (AttributeError, ImportError) as e:
        raise ExportError(f"reading {path}: cannot rebuild a pickled object ({e}); the classes of the "
                          "checkpoint's cfg must be importable") from e


def summarize(names):
    groups = {}
    for n in names:
        prefix = next((p for p in UNUSED_PREFIXES if n.startswith(p)), None)
        groups.setdefault(prefix + "*" if prefix else n, []).append(n)
    return ", ".join(f"{g} ({len(v)} tensors)" if len(v) > 1 or g.endswith("*") else g for g, v in sorted(groups.items()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="DP3 / ForeDiffusion / FlowPolicy / ManiCM / SDM training checkpoint (.ckpt)")
    ap.add_argument("output", help="policy checkpoint to write (.safetensors)")
    ap.add_argument("--no-ema", action="store_true", help="export state_dicts['model'] instead of the EMA weights")
    ap.add_argument("--sdm-sampler", choices=["one_step", "ddim"], default="one_step",
                    help="SDM: one generator call (the published policy) or the shipped config's DDIM rollouts")
    ap.add_argument("--policy", choices=["dp3", "foresight", "flowpolicy", "manicm", "sdm"],
                    help="override the policy detected from the config")
    ap.add_argument("--injection", choices=["early", "mid", "none"], default="early",
                    help="ForeDiffusion: how G_hat enters the U-Net (early = the released code's layout)")
    ap.add_argument("--corrected-sampler", action="store_true",
                    help="write legacy_sample_direction false (the corrected DDIM update) instead of the "
                         "diffusers 0.11.1 update the published results used")
    ap.add_argument("--report", help="also write a JSON report (config, source, dropped tensors) here")
    args = ap.parse_args(argv)
    try:
        ckpt = load_checkpoint(args.checkpoint)
        if not isinstance(ckpt, dict) or "cfg" not in ckpt:
            raise ExportError("checkpoint: no 'cfg' entry (not a DP3 workspace checkpoint?)")
        plain = to_plain(ckpt["cfg"])
        if not isinstance(plain, dict):
            raise ExportError("config: cfg is not a mapping")
        cfg = Cfg(resolve(plain, plain))
        config = translate_config(cfg, args)
        distilled = config["policy"] in ("manicm", "sdm")
        use_ema = not args.no_ema and not distilled
        if distilled and not args.no_ema:
            print(f"{config['policy']}: exporting state_dicts['model'], the distilled student (the distillation "
                  "scripts never update its ema_model)")
        source, state_dict = select_weights(ckpt, use_ema)
        tensors, dropped = split_tensors(state_dict)
        record_var_est(tensors, config)
        check_tensors(tensors, config)
        write_safetensors(args.output, tensors, {"format": FORMAT, "config": json.dumps(config)})
    except ExportError as e:
        print(f"export_pytorch_checkpoint: error: {e}", file=sys.stderr)
        return 2
    print(f"exported {len(tensors)} tensors from state_dicts['{source}'] ({config['policy']}) to {args.output}")
    if dropped:
        print(f"dropped {len(dropped)} tensors of modules the policy never runs: {summarize(dropped)}")
    if args.report:
        with open(args.report, "w") as f:
            json.dump({"source": source, "config": config, "dropped": sorted(dropped),
                       "exported": sorted(tensors)}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
