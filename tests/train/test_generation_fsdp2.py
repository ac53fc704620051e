"""Generation under FSDP2 keeps the processes in step. FSDP2 gathers each shard unit's parameters in its
forward, with every process, so OccVLA generates with Hugging Face's `synced_gpus` when it is sharded
(a process whose rows reached <eos> keeps stepping; transformers turns that on by itself only for modules
it sharded itself), and that in turn needs every process to make the same number of predict() calls:
the stage-3 meta-action cache pads a shorter share. A real 2-process gloo run, sharded as the training
loop shards OccVLA (tests/train/predict_fsdp2_worker.py); a hang fails the timeout (measured: without
the cache's padding it hangs; on this CPU/gloo run, uneven token counts alone did not hang even without
`synced_gpus`, so the synced flag is checked by value)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

from .runs import subprocess_env


def test_uneven_generation_and_an_uneven_cache_share_finish_under_fsdp2(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    worker = Path(__file__).resolve().parent / "predict_fsdp2_worker.py"
    outs = [tmp_path / f"rank{r}.json" for r in range(2)]
    procs = [subprocess.Popen([sys.executable, str(worker), str(outs[rank])],
                              env={**subprocess_env(), "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": "2",
                                   "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "OMP_NUM_THREADS": "1"})
             for rank in range(2)]
    try:
        codes = [p.wait(timeout=180) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert codes == [0, 0]
    for out in outs:
        result = json.loads(out.read_text())
        assert result["sharded"] and result["texts"] == 2
        # Every frame cached once on every process, the padding rows dropped.
        assert result["cached"] == [f"frame{i}" for i in range(5)]
