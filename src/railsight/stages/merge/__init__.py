"""The merges of a project mapped in chunks: each stage's product made from the chunks' products.

One module per stage of :data:`railsight.pipeline.CHUNK_STAGES` that has a
merge (``reconstruct``, ``ortho``, ``detect``), each defining
``merge(project, settings, progress, chunked_run)``, the stage's ``merge``
hook (:func:`railsight.pipeline.merge_hook`).  A merge imports no stage
module: what it shares with its stage (file layouts, layer writing) lives
in :mod:`railsight.io` and :mod:`railsight.core`.
"""
