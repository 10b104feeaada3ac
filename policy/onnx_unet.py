"""The denoising U-Net at batch 1 on a CPU through ONNX Runtime: the inference hot path.

Why: `act` runs the U-Net ten times per chunk on one observation. At that size torch spends
most of a call in per-op overhead and in MKL's matrix kernels, which take a generic path on
AMD CPUs; ONNX Runtime runs the same graph with fused conv/norm kernels and its own GEMM,
about 3x faster per call here (see benchmarks/policy.py). The graph is exported from the
loaded weights when a policy is built, in memory; nothing is read from or written to disk.

`OnnxDenoiser` is a drop-in for `TemporalUNet.denoise` at the exported shape; any other
shape, or a machine without onnxruntime, keeps the torch path (same function, to ~1e-6).
"""

from __future__ import annotations

import io
import logging
import warnings

import torch
from sgdapp.policy.unet import TemporalUNet
from torch import nn

log = logging.getLogger(__name__)


class _DenoiseGraph(nn.Module):
    """`denoise` with every block's FiLM parameters as one (B, sum 2*cout) input, for export."""

    def __init__(self, unet: TemporalUNet):
        super().__init__()
        self.unet = unet
        self.sizes = [block.cout * 2 for block in unet.res_blocks()]

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        return self.unet.denoise(x, list(torch.split(film, self.sizes, dim=1)))


class OnnxDenoiser:
    """`unet.denoise` for inputs of shape (1, horizon, action_dim), run by ONNX Runtime."""

    def __init__(self, unet: TemporalUNet, horizon: int, action_dim: int, threads: int = 1):
        import onnxruntime as ort

        graph = _DenoiseGraph(unet).eval()
        x = torch.zeros(1, horizon, action_dim)
        film = torch.zeros(1, sum(graph.sizes))
        buf = io.BytesIO()
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the exporter's deprecation and shape-inference chatter
            torch.onnx.export(graph, (x, film), buf, dynamo=False, input_names=["x", "film"], output_names=["y"])
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        self.session = ort.InferenceSession(buf.getvalue(), opts, providers=["CPUExecutionProvider"])
        self.shape = tuple(x.shape)
        self.torch_denoise = unet.denoise

    def __call__(self, x: torch.Tensor, films: list[torch.Tensor]) -> torch.Tensor:
        if tuple(x.shape) != self.shape or x.device.type != "cpu":
            return self.torch_denoise(x, films)
        feed = {"x": x.detach().contiguous().numpy(), "film": torch.cat(films, dim=1).detach().numpy()}
        return torch.from_numpy(self.session.run(None, feed)[0])


def onnx_denoiser(unet: TemporalUNet, horizon: int, action_dim: int, threads: int = 1) -> OnnxDenoiser | None:
    """An OnnxDenoiser, or None (torch stays in use) when onnxruntime or the export is not available."""
    try:
        return OnnxDenoiser(unet, horizon, action_dim, threads)
    except ImportError:
        log.info("onnxruntime is not installed; the U-Net runs in torch")
    except Exception as exc:  # an exporter or runtime that cannot take this graph: torch still can
        log.warning("ONNX export of the U-Net failed (%s); the U-Net runs in torch", exc)
    return None
