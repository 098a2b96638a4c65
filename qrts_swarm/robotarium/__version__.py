"""rps 2.1's rps/__version__.py, which is empty: offered so `import rps.__version__` works as under rps 2.1."""
