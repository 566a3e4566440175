"""The ``jaxstab`` command line (``jaxstab.cli.main``), its progress output, plots and demo."""
