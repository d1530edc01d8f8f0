"""Experiments (§5.4, §6.3): the field test, the dream test, the whole pipeline and its report.

- `fieldtest.field_test` — controllers by name on the same sequence of pile states (Fig. 14–15);
- `dreamtest.dream_test` — the same controllers inside the dream, primed on one pile;
- `pipeline.run_pipeline` — every stage from the worksite recordings to `report.md`, each
  stage skipped when its outputs exist for the same inputs and config (`stages`);
- `presets.PIPELINE_PRESETS` — `tiny` (tests), `quick` (`make demo`), `paper`.

This is the last stage: it may import every stage before it; nothing imports it.
"""
