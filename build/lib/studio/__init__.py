"""Cantabile Studio: watch, hear and steer a performance in the browser."""
