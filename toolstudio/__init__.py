"""toolstudio: a robot designs its own bent-wire tool (Tool-Net, IROS 2020), then bends it."""

__version__ = "0.1.0"
