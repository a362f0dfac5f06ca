# The documentation site: `mkdocs serve` to read it while editing, `mkdocs build --strict` to build it
# into site/ (what .ci/run and tests/test_docs.py do: a warning, a broken link or reference, or a
# docstring that no longer parses, fails).  The build needs no network: no web fonts, no external
# plugins' downloads; MathJax is loaded by the reader's browser when a page with equations is shown
# (docs/js/mathjax.js).
site_name: kfcal
site_description: Sequential (Kalman filter) calibration of a SINS tumbled in an imperfect cube on a slab
docs_dir: docs
exclude_docs: |
  hooks.py
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  font: false            # no web fonts: the build and the pages fetch none
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

hooks:
  - docs/hooks.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [build/api-sources]   # made by docs/hooks.py: the installed names over the repository's folders
          options:
            extensions:
              - !relative $config_dir/docs/hooks.py   # Sphinx roles in the docstrings shown as code
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - footnotes
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true

extra_javascript:
  - js/mathjax.js   # loads MathJax in the browser on the pages with equations only

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Your own log: your-log.md
  - Sequences: sequences.md
  - Noise: noise.md
  - The result file and health: results.md
  - Following and early stop: following.md
  - The viewer: viewer.md
  - Planning and studies: planning.md
  - The certificate: certificate.md
  - The fixture certificate: fixture.md
  - Speed: speed.md
  - Bad input and faults: faults.md
  - Limits and decisions: limits.md
  - How it works: theory.md
  - Comparisons: comparisons.md
  - API reference:
      - api/index.md
      - Library calls: api/library.md
      - Results and health: api/result.md
      - Certificate: api/certificate.md
      - State layout: api/state.md
      - Measurements and events: api/measurements.md
      - Filter and batch solver: api/estimation.md
      - Following a log: api/follow.md
      - Physical models: api/models.md
      - Fixtures: api/fixtures.md
      - Logs and sequences: api/sequences.md
  - Contributing: contributing.md
