"""``twind eval --ray``: a sweep's policies spread over a Ray cluster, one worker per GPU.

The driver splits the policy list into as many contiguous parts as the cluster has GPUs
(on a CPU-only cluster: CPUs), sends each part to a Ray task (``num_gpus=1``, or
``num_cpus=1``) with the checkpoint files' bytes (workers need no shared disk), and each
task runs ``evaluate_sweep`` on its part exactly as a local run would. Results come back
in the policies' order, so the report is the local one's.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .evaluate import Episode, EvalConfig, EvalResult

INSTALL_HINT = "twind eval --ray needs Ray: pip install ray  (or pip install 'realissim[ray]')"


def available() -> bool:
    """Whether Ray is installed here (without importing it: see ``evaluate_on_ray``)."""
    if "ray" in sys.modules:
        return sys.modules["ray"] is not None
    return importlib.util.find_spec("ray") is not None


@dataclass(frozen=True)
class Job:
    """What one worker evaluates: everything a remote process needs, as plain data."""

    scene: str
    backend: str
    device: str
    specs: tuple[str, ...]
    blobs: tuple[bytes | None, ...]  # checkpoint file contents (None for hold/expert)
    episodes: tuple[Episode, ...]
    nworld: int
    config: EvalConfig
    period_s: float = 0.5  # a checkpoint's replanning period
    flow_steps: int | None = None  # Euler steps per chunk (None: the checkpoint's)
    progress_noise: bool = False  # progress's flow start drawn too (calm_progress)


def run_job(job: Job) -> list[tuple[str, int | None, EvalResult]]:
    """Evaluate a job's policies in this process (a Ray task's body, or a local call)."""
    from .core import build
    from .eval_cli import make_policy
    from .evaluate import evaluate_sweep
    from .scene import load_scene

    model = build(load_scene(job.scene), job.backend, job.device)
    with tempfile.TemporaryDirectory(prefix="twind-eval-") as tmp:
        pols, steps = [], []
        for k, (spec, blob) in enumerate(zip(job.specs, job.blobs)):
            path = spec
            if blob is not None:  # the file's own name: a step read from it stays the same
                (Path(tmp) / f"{k:04d}").mkdir()
                path = str(Path(tmp) / f"{k:04d}" / Path(spec).name)
                Path(path).write_bytes(blob)
            pol, step = make_policy(path, model, job.device, job.period_s, job.flow_steps,
                                    job.progress_noise)
            pols.append(pol)
            steps.append(step)
        res = evaluate_sweep(model, pols, list(job.episodes), job.nworld, job.config)
    return list(zip(job.specs, steps, res))


def split(specs: list[str], parts: int) -> list[list[str]]:
    """``specs`` in ``parts`` contiguous, near-equal, non-empty parts (order kept)."""
    parts = max(1, min(parts, len(specs)))
    q, r = divmod(len(specs), parts)
    out, a = [], 0
    for i in range(parts):
        b = a + q + (1 if i < r else 0)
        out.append(specs[a:b])
        a = b
    return out


def workers(resources: dict) -> tuple[int, bool]:
    """(how many workers, whether they are GPUs) from ``ray.cluster_resources()``."""
    gpus = int(resources.get("GPU", 0))
    if gpus:
        return gpus, True
    return max(1, int(resources.get("CPU", 1))), False


def evaluate_on_ray(scene: str, backend: str, device: str, specs: list[str],
                    episodes: list[Episode], nworld: int, config: EvalConfig,
                    address: str | None = None, period_s: float = 0.5,
                    flow_steps: int | None = None, progress_noise: bool = False, log=None
                    ) -> list[tuple[str, int | None, EvalResult]]:
    """Evaluate ``specs`` on a Ray cluster (``address``, or a local one on 127.0.0.1)."""
    if not available():
        raise ImportError(INSTALL_HINT)
    if not address:
        # a local cluster needs no other host: Ray then advertises and binds 127.0.0.1 only
        # (read when ray is first imported; ray.init's _node_ip_address="127.0.0.1" is
        # replaced by the host's address)
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(include_dashboard=False, log_to_driver=False)
        started = True
    try:
        n, gpu = workers(ray.cluster_resources())
        parts = split(list(specs), n)
        if log is not None:
            log(f"ray: {len(parts)} workers ({'GPU' if gpu else 'CPU'}) for {len(specs)} "
                f"policies")
        task = ray.remote(num_gpus=1)(run_job) if gpu else ray.remote(num_cpus=1)(run_job)
        dev = device
        if gpu and (backend == "mujoco-warp" or device.startswith("cuda")):
            dev = "cuda"  # each task sees its one GPU as cuda:0, whatever its index here
        refs = [task.remote(Job(scene, backend, dev, tuple(p), tuple(_blob(s) for s in p),
                                tuple(episodes), nworld, config, period_s, flow_steps,
                                progress_noise))
                for p in parts]
        out = []
        for part in ray.get(refs):
            out += part
        return out
    finally:
        if started:
            ray.shutdown()


def _blob(spec: str) -> bytes | None:
    if spec in ("hold", "expert"):
        return None
    p = Path(spec)
    if not p.is_file():
        raise FileNotFoundError(f"policy {spec!r}: not 'hold', 'expert' or a checkpoint file")
    return p.read_bytes()
