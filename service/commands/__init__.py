"""CLI sub-commands, one module each. A module exposes ``command`` (a click command) and imports
pipeline code inside the command body, so ``geoloc --help`` never loads torch or numba."""
