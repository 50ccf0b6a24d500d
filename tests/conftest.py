"""Test-session settings: one intra-op thread.

On these 2-core machines two torch threads on tiny tensors can be 40-250x slower under load
(docs/performance.md); the suite's tensors are small, so one thread is both faster and steadier.
"""

import torch

torch.set_num_threads(1)
