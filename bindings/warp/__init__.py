"""torch.autograd wrappers of the Warp kernels, one module per op (found by the registry)."""
