"""Multi-view depth consistency and TSDF fusion (see ``docs/pipeline.md``)."""
