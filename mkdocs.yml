site_name: vadv2-serve
site_description: VADv2 probabilistic planner, its ONNX export and the inference service
docs_dir: docs
theme:
  name: readthedocs
# The pages link the repository's own files (pictures, reports, the model card) as ../<path>, as
# GitHub shows them; the hook puts those files on the site under the same paths.
hooks:
  - docs/hooks.py
exclude_docs: |
  hooks.py
  __pycache__/
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
# Every broken link, anchor or page left out of the nav is a warning, so `mkdocs build --strict`
# fails on it.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  not_found: warn
nav:
  - Home: index.md
  - The model and its training: model.md
  - Closed-loop evaluation: closed-loop.md
  - HTTP API: api.md
  - Model versions: versions.md
  - Reliability: reliability.md
  - Performance: performance.md
  - Deployment: deployment.md
  - Development: development.md
