"""Text and image encoders (CLIP, DeBERTa, ResNet, and third-party ones through pluggy
entry points), and the on-disk feature cache. Not built yet; see issue 3."""
