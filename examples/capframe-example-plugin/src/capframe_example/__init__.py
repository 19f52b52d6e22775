"""An example third-party capframe plugin: the ``handover`` task and the ``grip-camera``
evidence source (see the package README and capframe's docs/plugins.md)."""
