"""The benchmark in nuScenes format: export (``export``), schema check (``schema``), readers (``reader``)."""
