site_name: armtrack
site_description: 3D arm tracking from one IMU and one camera, for rehabilitation at home
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            heading_level: 3
            docstring_style: sphinx
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - Your own recording: tutorials/own-recording.md
      - "Home set-up: the camera": tutorials/home-camera.md
      - "Home set-up: the IMU, recording, live": tutorials/home-imu.md
      - Validating against motion capture: tutorials/motion-capture.md
  - How-to:
      - The command line: guide/command-line.md
      - The Python API: guide/python-api.md
      - Clinical measures and the report: guide/clinical.md
      - "Offline: smoothing, batches, tuning": guide/offline.md
      - Start-up, the cache, archives: guide/startup.md
  - Concepts:
      - Frames and units: concepts/frames-and-units.md
      - The session folder: concepts/session-folder.md
      - Fusion modes: concepts/modes.md
      - Architecture and sensors: architecture.md
      - "Extending: states, measurements, noise": concepts/extending.md
      - The CAMSHIFT tracker: concepts/tracker.md
      - Orientation from raw inertial data: concepts/orientation.md
      - A moving shoulder: concepts/shoulder.md
      - The simulator: concepts/simulator.md
  - Results:
      - Real arms: results/real-arms.md
      - Real arms on video: results/real-video.md
      - Reliability: results/reliability.md
  - Reference:
      - API: reference/api.md
  - Development: development.md
