"""redlight: train and evaluate VLA driving policies with behavioral reweighting and auxiliary rule tokens."""

__version__ = "0.1.0"
