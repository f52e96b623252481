"""Thin environment wrappers shared by macd_mamujoco.py and macd_smac.py: arrays with a fixed agent axis."""
