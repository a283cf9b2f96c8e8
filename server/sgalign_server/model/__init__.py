"""SGAligner++ in PyTorch: unimodal encoders, masked attention fusion, losses, checkpoints.

Import the parts you need (``from sgalign_server.model.encoder import load_encoder``); nothing
here loads weights or the text model at import time.
"""
