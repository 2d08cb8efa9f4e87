"""SharpSplat: 3D Gaussian Splatting of buildings with building-edge supervision."""

__version__ = "0.1.0"
