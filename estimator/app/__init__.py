"""The applications built on the inference core: the ``armtrack`` command line (``cli``), live
fusion from sensor threads (``live``), benchmarks (``bench``) and plots (``plot``)."""
