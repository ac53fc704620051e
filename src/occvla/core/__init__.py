"""The lowest layer: definitions every other layer shares (meta actions, NuScenes-QA vocabulary, rigid
transforms). Imports nothing from occvla."""
