"""The whole sampler (DDIM or flow) at batch 1 on a CPU through ONNX Runtime: the inference hot path.

Why: `act` runs the U-Net ten times per chunk on one observation. At that size torch spends
most of a call in per-op overhead and in MKL's matrix kernels, which take a generic path on
AMD CPUs; ONNX Runtime runs the same graph with fused conv/norm kernels and its own GEMM,
about 3x faster per U-Net call here. Running the whole chain as one graph (the FiLM table, ten
U-Net calls and the DDIM updates in an ONNX `Loop`) also removes the per-step Python, torch
and run-call overhead, another ~8 ms per chunk (see benchmarks/policy.py).

How: one denoising step (U-Net plus DDIM update, with the step's coefficients as an input) is
traced from the loaded weights and becomes the body of a `Loop` over the schedule. Tracing one
step, not the unrolled chain, keeps the export under a second. The DDIM coefficients are read
from the diffusers scheduler the model trains with; the finished graph is checked against the
torch chain (`PointCloudDiffusionNet.chain`) once when built and is not used if they differ. Everything is
built in memory: nothing is read from or written to disk.

The flow head's Euler steps have the same affine form, so one graph serves both heads.

`OnnxSampler` is a drop-in for `PointCloudDiffusionNet.chain` at batch 1; any other shape, a CUDA tensor, or
a machine without onnxruntime keeps the torch path (same function, to ~1e-6).
"""

from __future__ import annotations

import io
import logging
import warnings

import numpy as np
import torch
from diffusers import DDIMScheduler
from sgdapp.policy.network.diffusion import PointCloudDiffusionNet, flow_times
from sgdapp.policy.network.unet import TemporalUNet
from torch import nn

log = logging.getLogger(__name__)

N_COEF = 5
"""A sampler step (DDIM with eta = 0, or a flow Euler step) is x' = A * clip(u x + v y) + B x + C y
for the U-Net output y: (u, v, A, B, C)."""


def ddim_coefficients(sched: DDIMScheduler) -> tuple[np.ndarray, float | None]:
    """(S, 5) coefficients of each step of `sched`'s current schedule, and the clip range (None: no clip).

    The same quantities diffusers' `DDIMScheduler.step` uses (eta = 0): the predicted clean sample
    p0 and noise eps are affine in (x, y), and x' = sqrt(a_prev) clip(p0) + sqrt(1 - a_prev) eps.
    """
    cfg = sched.config
    if cfg.thresholding or cfg.prediction_type not in ("sample", "epsilon"):
        raise ValueError(f"no closed form for this DDIM configuration ({cfg.prediction_type}, thresholding)")
    stride = cfg.num_train_timesteps // sched.num_inference_steps
    rows = []
    for t in sched.timesteps.tolist():
        a = float(sched.alphas_cumprod[t])
        prev = t - stride
        a_prev = float(sched.alphas_cumprod[prev]) if prev >= 0 else float(sched.final_alpha_cumprod)
        sa, sb, sap, sbp = np.sqrt(a), np.sqrt(1 - a), np.sqrt(a_prev), np.sqrt(1 - a_prev)
        if cfg.prediction_type == "sample":  # p0 = y, eps = (x - sa y) / sb
            rows.append((0.0, 1.0, sap, sbp / sb, -sbp * sa / sb))
        else:  # eps = y, p0 = (x - sb y) / sa
            rows.append((1 / sa, -sb / sa, sap, 0.0, sbp))
    clip = float(cfg.clip_sample_range) if cfg.clip_sample else None
    return np.asarray(rows, np.float32), clip


def flow_coefficients(steps: int, clip_sample: bool) -> tuple[np.ndarray, float | None]:
    """(S, 5) coefficients of the flow head's Euler steps: x' = x + w (clip(y) - x), w = dt / (1 - t)."""
    w = (1.0 / steps) / (1.0 - flow_times(steps).numpy().astype(np.float64))
    rows = np.stack([np.zeros(steps), np.ones(steps), w, 1.0 - w, np.zeros(steps)], axis=1)
    return rows.astype(np.float32), (1.0 if clip_sample else None)


def step_schedule(model: PointCloudDiffusionNet) -> tuple[torch.Tensor, np.ndarray, float | None]:
    """(step-embedding values (S,), coefficients (S, 5), clip) of the model's configured head."""
    d = model.cfg.diffusion
    if d.head == "flow":
        coefs, clip = flow_coefficients(d.inference_steps, d.clip_sample)
        return model.flow_embedding_step(flow_times(d.inference_steps)), coefs, clip
    sched = model.infer_scheduler
    sched.set_timesteps(d.inference_steps)
    coefs, clip = ddim_coefficients(sched)
    return sched.timesteps, coefs, clip


class _StepGraph(nn.Module):
    """One denoising step with its FiLM row and DDIM coefficients as inputs, for export."""

    def __init__(self, unet: TemporalUNet, clip: float | None):
        super().__init__()
        self.unet, self.clip = unet, clip
        self.sizes = [block.cout * 2 for block in unet.res_blocks()]

    def forward(self, x: torch.Tensor, film: torch.Tensor, coef: torch.Tensor) -> torch.Tensor:
        y = self.unet.denoise(x, list(torch.split(film, self.sizes, dim=1)))
        u, v, a, b, c = coef.unbind()
        p0 = u * x + v * y
        if self.clip is not None:
            p0 = p0.clamp(-self.clip, self.clip)
        return a * p0 + b * x + c * y


def _film_weights(unet: TemporalUNet, timesteps: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The FiLM table as films = mish(cond) @ W + T: W (C, F) stacks every block's condition part,
    T (S, F) its step part plus bias (constant per checkpoint; see TemporalUNet.film_table)."""
    with torch.no_grad():
        s = nn.functional.mish(unet.step(timesteps))
        d = s.shape[-1]
        w, table = [], []
        for block in unet.res_blocks():
            lin = block.film[1]
            w.append(lin.weight[:, d:].t())
            table.append(s @ lin.weight[:, :d].t() + lin.bias)
        return torch.cat(w, 1).numpy().astype(np.float32), torch.cat(table, 1).numpy().astype(np.float32)


def _sampler_model(model: PointCloudDiffusionNet):
    """The ONNX model: noise (1, H, D), cond (1, C) -> actions (1, H, D), a Loop over the DDIM steps."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    cfg, unet = model.cfg, model.unet
    timesteps, coefs, clip = step_schedule(model)
    w_cond, t_table = _film_weights(unet, timesteps)
    n_steps, n_film = t_table.shape

    x = torch.zeros(1, cfg.horizon, cfg.action_dim)
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's deprecation and shape-inference chatter
        torch.onnx.export(
            _StepGraph(unet, clip).eval(), (x, torch.zeros(1, n_film), torch.zeros(N_COEF)), buf, dynamo=False,
            input_names=["x", "film", "coef"], output_names=["x_next"],
        )  # fmt: skip
    step = onnx.load_from_string(buf.getvalue())
    g = step.graph

    # Loop body: (i, cond, x) -> (cond, x_next); its step nodes read the weights from the outer graph.
    body_nodes = [
        helper.make_node("Gather", ["films", "i"], ["film_i"], axis=0),  # (1, F)
        helper.make_node("Unsqueeze", ["film_i", "zero"], ["film"]),
        helper.make_node("Gather", ["coefs", "i"], ["coef"], axis=0),  # (5,)
        helper.make_node("Identity", ["x_in"], ["x"]),
        *g.node,
        helper.make_node("Identity", ["loop_cond"], ["loop_cond_out"]),
    ]
    f32 = TensorProto.FLOAT
    body = helper.make_graph(
        body_nodes,
        "ddim_step",
        [
            helper.make_tensor_value_info("i", TensorProto.INT64, []),
            helper.make_tensor_value_info("loop_cond", TensorProto.BOOL, []),
            helper.make_tensor_value_info("x_in", f32, list(x.shape)),
        ],
        [
            helper.make_tensor_value_info("loop_cond_out", TensorProto.BOOL, []),
            helper.make_tensor_value_info("x_next", f32, list(x.shape)),
        ],
    )
    main_nodes = [
        helper.make_node("Softplus", ["cond"], ["sp"]),  # mish(c) = c * tanh(softplus(c))
        helper.make_node("Tanh", ["sp"], ["tsp"]),
        helper.make_node("Mul", ["cond", "tsp"], ["mc"]),
        helper.make_node("MatMul", ["mc", "w_cond"], ["cond_part"]),  # (1, F)
        helper.make_node("Add", ["t_table", "cond_part"], ["films"]),  # (S, F)
        helper.make_node("Loop", ["n_steps", "true", "noise"], ["actions"], body=body),
    ]
    inits = [
        *g.initializer,
        numpy_helper.from_array(w_cond, "w_cond"),
        numpy_helper.from_array(t_table, "t_table"),
        numpy_helper.from_array(coefs, "coefs"),
        numpy_helper.from_array(np.array(n_steps, np.int64), "n_steps"),
        numpy_helper.from_array(np.array(True), "true"),
        numpy_helper.from_array(np.array([0], np.int64), "zero"),
    ]
    graph = helper.make_graph(
        main_nodes,
        "ddim_sampler",
        [
            helper.make_tensor_value_info("noise", f32, list(x.shape)),
            helper.make_tensor_value_info("cond", f32, [1, model.cond_dim]),
        ],
        [helper.make_tensor_value_info("actions", f32, list(x.shape))],
        inits,
    )
    out = helper.make_model(graph, opset_imports=step.opset_import, ir_version=step.ir_version)
    onnx.checker.check_model(out)
    return out.SerializeToString()


class OnnxSampler:
    """`model.chain` for noise (1, horizon, action_dim) and a condition (1, C), run by ONNX Runtime."""

    def __init__(self, model: PointCloudDiffusionNet, threads: int = 1, tolerance: float = 1e-4):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(_sampler_model(model), opts, providers=["CPUExecutionProvider"])
        self.shapes = ((1, model.cfg.horizon, model.cfg.action_dim), (1, model.cond_dim))
        self.torch_chain = model.chain
        # A graph that disagrees with the torch chain (a diffusers or exporter change) is never used.
        gen = torch.Generator().manual_seed(0)
        noise, cond = torch.randn(self.shapes[0], generator=gen), torch.randn(self.shapes[1], generator=gen)
        err = float((self._run(noise, cond) - model.chain(noise, cond)).abs().max())
        if not err <= tolerance:
            raise RuntimeError(f"the ONNX sampler differs from the torch chain by {err:.2g}")

    def _run(self, noise: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        feed = {"noise": noise.detach().contiguous().numpy(), "cond": cond.detach().contiguous().numpy()}
        return torch.from_numpy(self.session.run(None, feed)[0])

    def __call__(self, noise: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if (tuple(noise.shape), tuple(cond.shape)) != self.shapes or noise.device.type != "cpu":
            return self.torch_chain(noise, cond)
        return self._run(noise, cond)


def onnx_sampler(model: PointCloudDiffusionNet, threads: int = 1) -> OnnxSampler | None:
    """An OnnxSampler, or None (torch stays in use) when onnxruntime or the export is not available."""
    try:
        return OnnxSampler(model, threads)
    except ImportError:
        log.info("onnxruntime is not installed; the sampler runs in torch")
    except Exception as exc:  # an exporter or runtime that cannot take this graph: torch still can
        log.warning("the ONNX sampler is not available (%s); it runs in torch", exc)
    return None
