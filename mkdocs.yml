# The documentation site: `mkdocs build --strict` (warnings are errors) or `mkdocs serve`.
# Needs the docs extra (mkdocs, mkdocs-material, mkdocstrings[python]). docs/hooks.py generates the
# command-line reference from the CLI's parser and serves benchmarks/results/ under results/.
site_name: uvilar
site_description: Map-based visual localization for autonomous driving (U-ViLAR)
repo_url: https://github.com/uvilar/uvilar
edit_uri: ""
copyright: uvilar's code is under the Apache License 2.0; OSM data © OpenStreetMap contributors (ODbL)
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest

hooks:
  - docs/hooks.py

exclude_docs: |
  hooks.py
  __pycache__/

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            separate_signature: true
            heading_level: 2

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  not_found: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Walkthroughs:
      - walkthroughs/index.md
      - OSM → simulated drives: walkthroughs/osm-simulated.md
      - nuScenes + HD map: walkthroughs/nuscenes.md
      - KITTI + OSM: walkthroughs/kitti.md
      - Your own drive: walkthroughs/own-drive.md
  - Guide:
      - Conventions: guide/conventions.md
      - Maps: guide/maps.md
      - "HD maps: Lanelet2, Argoverse 2": hd-maps.md
      - "Map sources: plugins, GeoJSON, corridors": map-sources.md
      - Datasets: guide/datasets.md
      - Simulated drives: guide/simulate.md
      - Train, infer, evaluate: guide/training.md
      - Tracking: guide/tracking.md
      - Writing a model plugin: guide/plugins.md
      - Deploying a model (ONNX): deploying.md
      - Files from strangers: files-from-strangers.md
      - Outputs and locks: outputs.md
  - File formats:
      - Tile store: formats/tile-store.md
      - Sample set: formats/sample-set.md
      - Predictions: formats/predictions.md
  - The model: model.md
  - Results:
      - Benchmarks: benchmarks.md
      - Lab notes: lab-notes.md
      - Tables:
          - Accuracy: results/accuracy/results.md
          - Accuracy, earlier defaults: results/accuracy/results-earlier-defaults.md
          - Accuracy over seeds: results/accuracy/seeds/results.md
          - Accuracy over seeds, 400 steps: results/accuracy/seeds-400/results.md
          - "Accuracy over seeds: the paper-literal variant": results/accuracy/seeds-400-paper/results.md
          - "Accuracy over seeds: reloc": results/accuracy/seeds-400-reloc/results.md
          - "Accuracy over seeds: reloc, the paper-literal variant": results/accuracy/seeds-400-reloc/paper-literal-seed0.md
          - Heading experiments: results/accuracy/heading-experiments.md
          - Tracking: results/tracking/results.md
          - Paper-scale configs: results/scale/results.md
          - Deployment (ONNX, INT8): results/deploy/results.md
          - Map builds: results/maps/README.md
  - Reference:
      - Command line: reference/cli.md
      - Python API:
          - reference/api/index.md
          - Maps: reference/api/maps.md
          - Datasets: reference/api/datasets.md
          - Models: reference/api/model.md
          - Checkpoints: reference/api/checkpoint.md
          - Released weights: reference/api/release.md
          - Deployment: reference/api/deploy.md
  - Project layout: layout.md
  - Data and licences: licences.md
