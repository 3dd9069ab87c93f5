"""The network and its learning: autoencoder, text encoder, MoT, flow matching, DPT heads,
training, checkpoints and the representation analysis."""
