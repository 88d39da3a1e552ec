"""The viewer page: ES modules, shaders and WebAssembly, installed as the package's data (illumgrid/web)."""
