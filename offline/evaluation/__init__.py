"""The paper's evaluation, the confidence calibration, the model card."""
