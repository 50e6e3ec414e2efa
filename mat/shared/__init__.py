"""What every dialmat package shares, torch-free: the registry class and its one error wording,
atomic writes, and the lazy exports of a package written once in its stub.

It lives in `mat`, the lowest package, and imports the standard library alone (no torch, no
numpy), so a CLI that only lists or reports starts in a fraction of a second.

>>> from mat.shared.atomic import atomic_write_text
>>> callable(atomic_write_text)
True
"""
