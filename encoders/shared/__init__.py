"""What every dialmat package shares, torch-free: the plugin manager, the registries, atomic
writes and progress bars.

It lives under `encoders`, the lowest package that may use pluggy (`mat` needs torch alone), and
importing it imports no torch, so a CLI that only lists or reports starts in a fraction of a
second.

>>> from encoders.shared.atomic import atomic_write_text
>>> from encoders.shared.registry import Registry
>>> callable(atomic_write_text), Registry.__name__
(True, 'Registry')
"""
