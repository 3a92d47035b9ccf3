"""One trainer process for tests/test_dcp_resharding.py, started by torchrun (or plain python for one rank).

``python tests/dcp_worker.py MODE OVERRIDES_JSON [ARG]``:
  train    train with the overrides (``--resume`` when ARG is "resume")
  inspect  build the run's state, resume it from its newest checkpoint, write the gathered state (rank 0) to
           ARG, then continue the run with ``train(resume=True)`` in the same process group
  kill     train, and SIGKILL this process inside the DCP save of step ARG, after the shard files and before
           the metadata (a real kill -9: no handler, no clean-up)
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> None:
    import torch

    torch.set_num_threads(1)
    from pointdit.train.config import load_config
    from pointdit.train.trainer import train

    mode, overrides = sys.argv[1], json.loads(sys.argv[2])
    arg = sys.argv[3] if len(sys.argv) > 3 else ""
    cfg = load_config(ROOT / "configs" / "tiny.yaml", overrides)
    if mode == "train":
        train(cfg, resume=arg == "resume")
    elif mode == "inspect":
        inspect(cfg, Path(arg))
        train(cfg, resume=True)
    elif mode == "kill":
        from torch.distributed.checkpoint import FileSystemWriter

        real_finish = FileSystemWriter.finish

        def finish(self, metadata, results):
            if str(self.path).endswith(f"step_{int(arg):08d}"):
                os.kill(os.getpid(), signal.SIGKILL)
            return real_finish(self, metadata, results)

        FileSystemWriter.finish = finish
        train(cfg)
    else:
        raise SystemExit(f"mode={mode!r}: expected train, inspect or kill")


def inspect(cfg, out: Path) -> None:
    """The state right after a resume, gathered into the file format's dict (rank 0 writes it)."""
    import torch

    from pointdit.train.distributed import init_distributed
    from pointdit.train.saving import open_checkpointer
    from pointdit.train.trainer import build_state

    info = init_distributed(cfg.run.device)
    state, _ = build_state(cfg, info, resume=True)
    found = open_checkpointer(cfg, state, Path(cfg.run.out)).resume()
    full = state.state_dict()
    if info.is_main:
        torch.save({"found": found, "state": full, "world": info.world_size}, out)


if __name__ == "__main__":
    main()
