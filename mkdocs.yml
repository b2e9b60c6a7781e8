site_name: lato-data
site_description: LATO-style mesh dataset pipeline, streaming loader, T-Voxel VAE and flows
docs_dir: docs
site_dir: site

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

# with `mkdocs build --strict` every warning fails the build: a page left out of the nav, a nav entry
# or link to a missing page, a link to an unknown anchor, an absolute or unrecognised link
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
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

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Data pipeline: pipeline.md
  - Formats: formats.md
  - Commands: commands.md
  - On-disk format: format.md
  - Loader contract: loader.md
  - Model: model.md
  - Running on a cluster: cluster.md
  - How long will it take: projection.md
  - Curation: curation.md
  - Report: report.md
  - Conventions: conventions.md
  - Results: results.md
  - Testing: testing.md
  - API reference:
      - Loader: api/loader.md
      - process_asset: api/process.md
      - Format readers: api/format.md
