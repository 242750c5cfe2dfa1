"""The ``ghp-pyro`` command line (click). Commands parse, call the library and print."""
