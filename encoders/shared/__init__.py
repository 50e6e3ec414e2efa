"""What every dialmat package shares, torch-free: the plugin manager and the registries (atomic
writes are `mat.shared.atomic`; progress bars `encoders.progress`).

It lives under `encoders`, the lowest package that may use pluggy (`mat` needs torch alone), and
importing it imports no torch, so a CLI that only lists or reports starts in a fraction of a
second.

>>> from encoders.shared.registry import Registry
>>> Registry.__name__
'Registry'
"""
