"""Adapters: one module per source format, each turning its source into schema-v1 scenes.

Adapters are found through the `emp.adapters` entry-point group (see adapters/registry.py), so a user's
package can add `emp import <name>` without touching this project; the built-in ones use the same path.
"""
