"""followerml: the training side of "follower".

Builds augmented consecutive frame pairs (greenscreen injection of the authors' real quadcopter
footage plus a procedural quadcopter renderer), trains the temporal Siamese segmentation network
of Dunn & Tron (Table I, eqs. 1-5), exports it to ONNX for the Rust flight binary, and writes
the video/golden fixtures the Rust side tests against. Entry point: ``python -m followerml``
(see ``cli.py``).
"""

__all__ = ["__version__"]
__version__ = "0.1.0"
