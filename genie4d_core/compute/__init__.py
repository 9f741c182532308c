"""Where the tensors run: device selection (``device``) and multi-process data-parallel training (``distributed``).

Both are thin layers over torch's own tools (``torch.device``, ``torch.autocast``, ``torch.distributed`` as started by
``torchrun``); every training loop and runner calls the same functions on CPU and on CUDA."""

DEVICES = ("cpu", "cuda", "auto")
"""The accepted device names (``cuda:N`` too); kept here, torch-free, for the command-line parsers."""
