site_name: fasa
site_description: Fewer denoising steps for diffusion and flow-matching robot policies, found safely and served fast
repo_url: https://github.com/fasa-project/fasa
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - The algorithm: algorithm.md
  - Use it:
      - Your own policy and LeRobot: integrations.md
      - Serving: serving.md
      - Asynchronous execution: async.md
      - Calibrate and tune: tuning.md
  - Evaluation: evaluation.md
  - Speed: speed.md
  - Results:
      - What the measurements say: findings.md
      - Reproduction (ManiSkill3, U-Net): reproduction.md
      - The first-recipe policies (retired): history.md
      - Policy classes: classes.md
      - Meta-World: metaworld.md
      - LIBERO: libero.md
      - Training recipe factors: recipe.md
      - Shipped policies: policies.md
  - Architecture: architecture.md
  - API reference: api.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            show_source: false
            docstring_style: sphinx
            members_order: source
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
validation:
  # pages link to the committed results (results/, checkpoints/), which live beside docs/ in the repository
  links:
    not_found: info
    unrecognized_links: info
    absolute_links: info
