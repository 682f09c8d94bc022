site_name: jaxerode
site_description: A differentiable simulator, in JAX, of liquids eroding and corroding solids
docs_dir: docs
strict: true
# The hook renders the docstrings' reST roles (:class:`X`) as cross-references.
hooks:
  - docs/hooks/roles.py
exclude_docs: |
  /hooks/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Scenes: scenes.md
      - Differentiating a simulation: differentiating.md
      - Fitting: fitting.md
      - Writing a surface law: surface-laws.md
      - Rigid bodies and splitting: rigid-bodies.md
  - Examples:
      - examples.md
      - The flume: examples/flume.md
      - The settling tank: examples/settling_tank.md
      - Pitting: examples/pitting.md
      - The tablet: examples/tablet.md
      - The pillars: examples/pillars.md
      - Tumbling pieces: examples/tumble.md
      - Fitting: examples/fitting.md
      - Differentiating a plume: examples/differentiate_plume.md
  - API reference:
      - jaxerode: api/jaxerode.md
      - jaxerode.timestep: api/timestep.md
      - jaxerode.laws: api/laws.md
      - jaxerode.outputs: api/outputs.md
      - jaxerode.scene: api/scene.md
      - jaxerode.simulate: api/simulate.md
      - jaxerode.bodies: api/bodies.md
      - jaxerode.rigid: api/rigid.md
      - jaxerode.levelset: api/levelset.md
      - jaxerode.meshes: api/meshes.md
      - fitting: api/fitting.md
  - Architecture: architecture.md
  - Validation: validation.md
  - Benchmarks: benchmarks.md
