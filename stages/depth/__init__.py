"""Depth: conversion (Z = f B / d), per-branch crops, and the denoising of V5 and V6."""
