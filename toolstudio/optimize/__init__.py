"""The optimisation phase: tool and trajectory optimised through Tool-Net for a layout's tasks.

The public names are in one import, `toolstudio.optimize.optimizer`; this package module stays
empty so that importing a light module of it (`state`, `reach`) does not load torch.
"""
