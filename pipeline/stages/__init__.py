"""The stages that write a store, one module each, in pipeline order.

``ingest`` (annotations -> tables), ``features_import`` / ``features_encode`` (per-video
features), ``text`` (action text embeddings), ``windows`` (window tables, from the pure rules of
``pipeline.curation``) and ``materialise`` (the window tensors training reads). Each checks its
preconditions, writes under the dataset's writer lock and commits its manifest entry last.
"""
