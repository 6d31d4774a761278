"""Multi-GPU / multi-node training: the process group and the device of this rank.

Start with ``torchrun --nproc_per_node=G -m fourdrvo train ...``; the loop uses
DistributedDataParallel (NCCL on GPUs, gloo on CPU) and a DistributedSampler; ``batch_size`` is
the global batch (each rank takes batch_size / world_size). BatchNorm statistics are per rank
(standard DDP); ``sync_bn=True`` converts them to SyncBatchNorm on CUDA.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from fourdrvo.train.config import TrainConfig


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_type: str) -> DistInfo:
    if "RANK" not in os.environ or int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return DistInfo()
    backend = "nccl" if device_type == "cuda" else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def resolve_device(cfg: TrainConfig, info: DistInfo) -> torch.device:
    if cfg.device == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    else:
        kind = cfg.device
    if kind == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("device: cuda requested but no CUDA device is visible")
        torch.cuda.set_device(info.local_rank)
        return torch.device("cuda", info.local_rank)
    return torch.device("cpu")
