"""Deployment: the controller on a CAN bus (DBC file, watchdog node), ONNX export, and
hardware in the loop against the field."""
