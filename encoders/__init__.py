"""Text and image encoders behind one interface, registered through pluggy, and the feature cache.

The exports are listed once, in `encoders/__init__.pyi`, and imported on first use
(`mat.shared.lazy`), so that `import encoders.progress` and the other torch-free modules (the
plugin manager) do not pull in torch and the encoder libraries.

>>> import encoders
>>> enc = encoders.create_encoder("tiny-resnet")
>>> enc.modality, enc.embed_dim
('image', 64)
"""

from mat.shared import lazy

__getattr__, __dir__, __all__ = lazy.exports(__name__, __file__)
