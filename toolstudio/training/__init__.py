"""Pieces of Tool-Net training: data in RAM (`data`), fair scoring (`scoring`), the curve (`curve`).

The loop and its config live in `toolstudio.train`.
"""
