site_name: warp-organs
site_description: Contours to deformable particle organ models on NVIDIA Warp (CPU and CUDA)
docs_dir: docs
strict: true
nav:
  - Home: index.md
  - Architecture: architecture.md
  - User guide:
      - Contour input: guide/contours.md
      - Surfaces: guide/surface.md
      - Filling: guide/filling.md
      - Engine: guide/engine.md
      - Oriented skin: guide/oriented.md
      - Scenes: guide/scenes.md
      - Sweeps: guide/sweeps.md
      - Radiotherapy: guide/radiotherapy.md
      - "Viewers: ParaView, Slicer, Blender": guide/viewers.md
      - Stability and fuzzing: guide/robustness.md
      - Performance: guide/performance.md
      - Status: guide/status.md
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
