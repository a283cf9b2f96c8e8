"""The gRPC edge: servicer (translation), error mapping, settings and the composition root."""
