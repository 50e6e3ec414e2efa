# The documentation site: `make docs` (mkdocs build --strict, which .ci/run runs too); output in
# site/. Guides are written by hand, the API reference is generated from the docstrings by
# mkdocstrings, and the results pages (docs/results/) are generated from committed results
# files by `dialmat report`. Every code block of the site and the README runs or is parsed in
# tests/test_docs.py.
site_name: dialmat
site_description: >-
  Moment-based adversarial training (MAT) for any PyTorch embedding, and an open
  reimplementation of DialMAT.
docs_dir: docs
site_dir: site
strict: true
# Not pages: the API reference's griffe extensions, the results' notes (each page includes its
# own) and the results.md that `dialmat report` writes beside each data file.
exclude_docs: |
  _ext/
  results/*.notes.md
  results/**/results.md

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy

extra_css:
  - stylesheets/extra.css  # long code lines wrap (text blocks scroll)

# a broken link or anchor, an absolute link or a page left out of the nav fails the strict build
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
  links:
    not_found: warn
    anchors: warn

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight:
      pygments_lang_class: true  # a block's language as a class (language-text), for extra.css
  - pymdownx.superfences
  - pymdownx.snippets:  # docs/changelog.md includes the CHANGELOG from the root
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            # encoders re-exports mat.shared.registry's Registry, Entry and errors: load mat too
            preload_modules: [mat]
            extensions:
              - docs/_ext/doctest_blocks.py:DoctestBlocks  # doctests as pycon blocks
              # a field's comment on its line as its docstring; a dataclass's fields as Args
              - docs/_ext/field_comments.py:FieldComments
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 3
            show_submodules: false
            filters: ["!^_"]
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            # types in the signatures, each linked to its page here where it has one; an Args:
            # (or Attributes:, Returns:, Raises:) section renders as a table
            show_signature_annotations: true
            signature_crossrefs: true
            modernize_annotations: true  # Optional[int] reads int | None, as we write it
            docstring_section_style: table

nav:
  - Home: index.md
  - Guides:
      - MAT on your model: guides/mat.md
      - The methods and their budgets: guides/methods.md
      - The Hugging Face Trainer: guides/huggingface.md
      - Encoders and plugins: guides/encoders.md
      - Tasks and data: guides/tasks.md
      - Policies and variants: guides/policies.md
      - The run config: guides/config.md
      - The ablation runner: guides/ablation.md
      - The text benchmark: guides/text.md
      - Beyond one machine: guides/cluster.md
      - Performance: guides/performance.md
      - The design: guides/design.md
  - Results:
      - Quick: results/quick.md
      - Decisive: results/decisive.md
      - Budget sweep: results/budgets.md
      - Text: results/text.md
      - Text budget sweep: results/text-budgets.md
      - Robust accuracy: results/robust.md
  - API reference:
      - Overview: api/index.md
      - mat: api/mat.md
      - encoders: api/encoders.md
      - policies: api/policies.md
      - benchmarks: api/benchmarks.md
  - Notes:
      - Budgets, method by method: notes/budgets.md
      - The text budgets: notes/text-budgets.md
      - History: notes/history.md
      - Changelog: changelog.md
