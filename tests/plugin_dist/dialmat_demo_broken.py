"""A plugin whose import fails: the others must still load."""

raise ImportError("this demo plugin is broken on purpose")
