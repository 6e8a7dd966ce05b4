site_name: warp-organs
site_description: Contours to deformable particle organ models on NVIDIA Warp (CPU and CUDA)
docs_dir: docs
strict: true
nav:
  - Home: index.md
  - Architecture: architecture.md
  - Reference:
      - Python API: reference/api.md
      - Command line: reference/cli.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
