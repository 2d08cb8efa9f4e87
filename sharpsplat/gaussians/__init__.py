"""The model's parameters and activations, initialisation, densification, and PLY I/O."""
