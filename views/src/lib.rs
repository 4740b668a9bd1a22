//! modar-views: turns modar-core data into pictures (Rerun archetypes and blueprints,
//! egui textures, colormaps, DINO PCA, URDF robot posing). Built in the inspect issue.
