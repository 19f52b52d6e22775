"""capframe's built-in plugins, installed as the import package ``capframe_plugins``.

They register through the ``capframe`` entry-point group exactly as a third party's would.
"""
