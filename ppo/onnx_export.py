"""A loaded policy (`ppo.policy.Policy`) as an ONNX model: the deterministic action from a raw
observation, the normaliser folded in, runnable without JAX (onnxruntime, MuJoCo's C API, a robot).

The graph is built by hand with the `onnx` package: the maintained exporter, jax2onnx (0.17.1),
pins orbax-checkpoint below 0.11.37, and this project pins 0.12.13. It is small and fixed:

    x   = min(max((obs - center) / scale, low_in), high_in)    # the policy's input transform
    h_k = tanh(h_{k-1} @ W_k + b_k)                             # the actor's hidden layers
    out = h_K @ W + b
    a   = out                                   (gaussian: the mean)
        = low + (high - low) * al / (al + be),  al, be = 1 + softplus(split(out))   (beta: its mean)
    action = min(max(a, action_low), action_high)

`center`, `scale`, `low_in`, `high_in` [obs_size] hold the running normaliser (mean, sqrt(var +
eps), +-OBS_CLIP) and, with `rival_obs="fixed_scale"`, the competitive part's fixed scale (center
0); without `normalize_obs` the other entries pass through (0, 1, -inf, inf). Input `obs` float32
[batch, obs_size]; output `action` float32 [batch, action_size]. The model's metadata carries
the policy's (JSON `policy_meta`), so a user pads a Gymnasium observation with zeros.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from ppo import networks
from ppo.policy import Policy, load_policy, read_policies

OPSET = 17
IR_VERSION = 8  # what onnxruntime releases of the last years all read
INPUT, OUTPUT = "obs", "action"


def input_transform(policy: Policy) -> tuple[np.ndarray, ...]:
    """(center, scale, low, high) [obs_size] of `x = clip((obs - center) / scale, low, high)`, as
    `ppo.Trainer.normalize` transforms the racer's observation."""
    meta, cfg = policy.meta, policy.meta.config
    if cfg.get("input_norm", "none") != "none":
        raise NotImplementedError(
            f"input_norm={cfg['input_norm']!r}: the ONNX graph has no input normalisation layer; allowed: 'none'"
        )
    d, norm = meta.obs.obs_size, policy.normalizer
    racer = (lambda x: np.asarray(x)[policy.racer]) if meta.policy_sharing == "separate" else np.asarray
    center, scale = np.zeros(d, np.float32), np.ones(d, np.float32)
    low, high = np.full(d, -np.inf, np.float32), np.full(d, np.inf, np.float32)
    if meta.normalize_obs:
        center, scale = racer(norm.mean).astype(np.float32), np.sqrt(racer(norm.var) + meta.var_eps).astype(np.float32)
        low[:], high[:] = -meta.obs_clip, meta.obs_clip
    full = policy.trainer.cfg  # the file's config, fields it predates at their defaults
    if full.rival_obs == "fixed_scale":
        width = 2 * meta.obs.obs_slots
        rivals = networks.rival_scale(meta.obs.obs_slots, full.rival_x_scale, full.rival_v_scale)
        center[-width:], scale[-width:] = 0.0, np.asarray(rivals)
        low[-width:], high[-width:] = -meta.obs_clip, meta.obs_clip
    return center, scale, low, high


def policy_model(policy: Policy):
    """The ONNX ModelProto of `policy` (its seed and racer), see the module docstring."""
    import onnx
    from onnx import TensorProto, helper

    meta = policy.meta
    layers = _dense_layers(policy)
    consts: dict[str, np.ndarray] = {}  # initializer name -> value
    nodes = []
    center, scale, low, high = input_transform(policy)
    consts.update(
        center=center,
        scale=scale,
        in_low=low,
        in_high=high,
        act_low=np.asarray(meta.action_low, np.float32),
        act_high=np.asarray(meta.action_high, np.float32),
    )
    nodes += [
        helper.make_node("Sub", [INPUT, "center"], ["centered"]),
        helper.make_node("Div", ["centered", "scale"], ["scaled"]),
        helper.make_node("Max", ["scaled", "in_low"], ["floored"]),
        helper.make_node("Min", ["floored", "in_high"], ["h0"]),
    ]
    h = "h0"
    for i, (kernel, bias) in enumerate(layers):
        consts[f"W{i}"], consts[f"b{i}"] = kernel, bias
        last = i == len(layers) - 1
        nodes += [
            helper.make_node("MatMul", [h, f"W{i}"], [f"m{i}"]),
            helper.make_node("Add", [f"m{i}", f"b{i}"], ["out" if last else f"z{i}"]),
        ]
        if not last:
            nodes.append(helper.make_node("Tanh", [f"z{i}"], [f"h{i + 1}"]))
            h = f"h{i + 1}"
    nodes += _head_nodes(meta, consts)
    graph = helper.make_graph(
        nodes,
        "policy",
        [helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["batch", meta.obs.obs_size])],
        [helper.make_tensor_value_info(OUTPUT, TensorProto.FLOAT, ["batch", meta.action_size])],
        [onnx.numpy_helper.from_array(_constant(v), k) for k, v in consts.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="mjx_race")
    model.ir_version = IR_VERSION
    helper.set_model_props(model, {"policy_meta": meta.to_json(), "seed": str(policy.seed), "racer": str(policy.racer)})
    onnx.checker.check_model(model)
    return model


def _constant(value) -> np.ndarray:
    """A graph constant: floats as float32 (the model's type), integers (Split's sizes) as int64."""
    value = np.asarray(value)
    return value.astype(np.float32) if value.dtype.kind == "f" else value.astype(np.int64)


def _dense_layers(policy: Policy) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(kernel [in, out], bias [out])] of the actor's MLP, in order (this seed's, this racer's)."""
    params = jax.tree.map(np.asarray, policy.actor["params"])
    if policy.meta.policy_sharing == "separate":
        params = jax.tree.map(lambda x: x[policy.racer], params)
    mlp = params["MLP_0"]
    count = len([k for k in mlp if k.startswith("Dense_")])
    return [(np.asarray(mlp[f"Dense_{i}"]["kernel"]), np.asarray(mlp[f"Dense_{i}"]["bias"])) for i in range(count)]


def _head_nodes(meta, consts: dict) -> list:
    """Nodes from the MLP's `out` to the clipped deterministic `action`."""
    from onnx import helper

    clip = [helper.make_node("Max", ["mode", "act_low"], ["raised"]), helper.make_node("Min", ["raised", "act_high"], [OUTPUT])]
    if meta.distribution != "beta":
        return [helper.make_node("Identity", ["out"], ["mode"])] + clip
    low, high = consts["act_low"], consts["act_high"]
    consts.update(
        one=np.float32(networks.BETA_OFFSET), span=high - low, split=np.array([meta.action_size, meta.action_size], np.int64)
    )
    return [
        helper.make_node("Softplus", ["out"], ["soft"]),
        helper.make_node("Add", ["soft", "one"], ["ab"]),
        helper.make_node("Split", ["ab", "split"], ["alpha", "beta"], axis=-1),
        helper.make_node("Add", ["alpha", "beta"], ["total"]),
        helper.make_node("Div", ["alpha", "total"], ["unit"]),
        helper.make_node("Mul", ["unit", "span"], ["spanned"]),
        helper.make_node("Add", ["spanned", "act_low"], ["mode"]),
    ] + clip


def write_onnx(path: str, out_dir: str) -> list[str]:
    """One ONNX model per seed (and per racer of a `separate` cell) of the policy file at `path`
    (a file or a cell folder) in `out_dir`: seed_S.onnx, or seed_S_racer_R.onnx; their paths."""
    import onnx

    meta, _ = read_policies(path)
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for seed in range(meta.seeds):
        for racer in range(meta.racers):
            name = f"seed_{seed}" + (f"_racer_{racer}" if meta.racers > 1 else "") + ".onnx"
            onnx.save(policy_model(load_policy(path, seed, racer)), os.path.join(out_dir, name))
            written.append(os.path.join(out_dir, name))
    return written
