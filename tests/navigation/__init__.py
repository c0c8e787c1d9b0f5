"""Tests of app.navigation: graph, routing and spoken instructions."""
