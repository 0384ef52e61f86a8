"""Pipelines (layer 5): what runs the layers below in order.

- :mod:`gaft.pipelines.lightning`: the LightningCLI of ``gaft fit|validate|test|predict``;
- :mod:`gaft.pipelines.hazard`: the Stage 2 runner — an evaluation's settings, features (cached), feature files, the
  protocol;
- :mod:`gaft.pipelines.supervised`: the supervised PEFT baselines, trained per LOSO split;
- :mod:`gaft.pipelines.study`: studies (methods × seeds × protocol) as resumable steps, then the report.
"""
