"""What `sim` and `model` both rely on: the dataset schema, the policy protocol, and how a
command's processes live and write their outputs (one writer each, whole or not at all).

Small on purpose: `sim` never imports `model` and `model` never imports `sim`; both import this.
"""
