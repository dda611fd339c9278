"""Database operations of the API and the workers; every function takes ``session=`` by keyword."""
