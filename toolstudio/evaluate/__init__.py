"""The paper's experiments in simulation: protocol, baselines, oracle, random search, report.

`protocol.evaluate_layout` runs `toolstudio evaluate`; `reproduce.reproduce` runs `toolstudio
reproduce`; docs/evaluation.md describes both and the figures measured with the shipped model.
"""
