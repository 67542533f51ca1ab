"""The bundled configuration files, shipped as package data (``rqd.configs``)."""
