"""What `sim` and `model` both rely on: the dataset schema and the policy protocol.

Small on purpose: `sim` never imports `model` and `model` never imports `sim`; both import this.
"""
