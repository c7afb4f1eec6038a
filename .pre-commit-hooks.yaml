# pre-commit hook: check powerkit manifests before they are committed.
# `language: system` runs the `powerkit` found on PATH — the environment where your JAX and
# your plugins are installed, so plugin params are checked by the plugins you run with (a
# hook environment of its own would not have them). `files` matches YAML under any
# `experiments/` folder, where powerkit keeps manifests; other YAML (CI workflows,
# .pre-commit-config.yaml) is not a manifest. Override `files` in your
# .pre-commit-config.yaml for another layout. See docs/manifest.md, "Validating manifests in CI".
- id: powerkit-validate
  name: powerkit validate
  description: Validate powerkit experiment manifests (file:line:column of every problem; no JAX import).
  entry: powerkit validate
  language: system
  files: (^|/)experiments/.+\.ya?ml$
  types: [yaml]
