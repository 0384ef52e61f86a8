"""Synthetic forest benchmark (docs/method.md §12): a procedural RGB-D traversal corpus and an RGB hazard set.

``generate(out_dir, preset="tiny")`` writes both corpora in the formats of docs/method.md §2 so the real loaders,
prior and protocol run on them. Modules: ``textures`` (lookup-table noise), ``scene`` (primitives,
ground, poses), ``layout`` (random forests), ``materials`` (albedo tables), ``primitives`` (per-scene
arrays and bounding boxes), ``raycast`` (rays, ground and primitive hits, z-buffer), ``shading``
(albedo and normals of hits), ``sunlight`` (shadow map, canopy light), ``exposure`` (vignetting, grain,
tone curve), ``render`` (one frame from all of these), ``corpus`` (sequences, sensor model, rows),
``generate`` (folders, manifests, previews).
"""

from gaft.data.synth.corpus import HAZARD_CAMERA, TRAVERSAL_CAMERA, hazard_counts, hazard_plan, traversal_plan
from gaft.data.synth.generate import PRESETS, VERSION, counts, generate, settings_for, write_previews
from gaft.data.synth.scene import pitch_roll_from_normal

__all__ = ["HAZARD_CAMERA", "PRESETS", "TRAVERSAL_CAMERA", "VERSION", "counts", "generate", "hazard_counts",
           "hazard_plan", "pitch_roll_from_normal", "settings_for", "traversal_plan",
           "write_previews"]
