# The documentation site: `make docs` (tools/docs.sh) builds it in strict mode into site/; `make lint`
# builds it too, so a broken link, a missing anchor or a page outside the nav fails CI.
site_name: eventvla
site_description: Event-triggered asynchronous inference for VLA policies
docs_dir: docs
site_dir: site
strict: true
theme:
  name: mkdocs
nav:
  - Overview: index.md
  - Importing logs: importing.md
  - Policy: policy.md
  - Events: events.md
  - Deployment: deployment.md
  - Benchmark: benchmark.md
  - Results: results.md
  - Full size: fullsize.md
  - The embedded world: sim.md
  - Architecture: architecture.md
  - Pipelines: pipelines.md
  - Data contract: data.md
validation:
  omitted_files: warn
  not_found: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
