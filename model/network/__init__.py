"""The network: autoencoder, text encoder, Mixture-of-Transformers, flow matching, DPT heads,
the pixel pathway, and the configuration dataclasses with their size presets."""
