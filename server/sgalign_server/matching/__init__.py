"""Similarity, alignment score, registration and merging: numpy only, no torch, grpc or SQL."""
