"""Suite-wide settings. Tests run as 2 xdist workers on a 2-core machine: one intra-op thread per
worker avoids oversubscription (measured ~4x slower with torch's default threads under load)."""

import torch

torch.set_num_threads(1)
