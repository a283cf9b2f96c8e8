"""Importers and exporters: real datasets and files -> :class:`~sgalign_client.fragment.Fragment`."""
