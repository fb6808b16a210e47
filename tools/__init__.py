"""The repository's tooling beside the package (the HTML pages' check); the package never
imports it."""
