"""Tests of rendering episodes and the report page."""
