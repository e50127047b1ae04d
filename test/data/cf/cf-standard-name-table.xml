<?xml version="1.0"?>
<!-- The entries of the CF standard name table (version 84) that map.nc uses, for
     cfchecks -s without network access. Canonical units as in the table. -->
<standard_name_table>
  <version_number>84</version_number>
  <last_modified>2024-01-19T15:55:10Z</last_modified>
  <institution>Centre for Environmental Data Analysis</institution>
  <contact>support@ceda.ac.uk</contact>
  <entry id="sea_floor_depth_below_sea_surface">
    <canonical_units>m</canonical_units>
    <grib></grib>
    <amip></amip>
    <description></description>
  </entry>
  <entry id="sea_floor_depth_below_mean_sea_level">
    <canonical_units>m</canonical_units>
    <grib></grib>
    <amip></amip>
    <description></description>
  </entry>
  <entry id="sea_floor_depth_below_geoid">
    <canonical_units>m</canonical_units>
    <grib></grib>
    <amip></amip>
    <description></description>
  </entry>
  <entry id="sea_floor_depth_below_reference_ellipsoid">
    <canonical_units>m</canonical_units>
    <grib></grib>
    <amip></amip>
    <description></description>
  </entry>
  <entry id="height_above_sea_floor">
    <canonical_units>m</canonical_units>
    <grib></grib>
    <amip></amip>
    <description></description>
  </entry>
  <entry id="projection_x_coordinate">
    <canonical_units>m</canonical_units>
    <grib></grib>
    <amip></amip>
    <description></description>
  </entry>
  <entry id="projection_y_coordinate">
    <canonical_units>m</canonical_units>
    <grib></grib>
    <amip></amip>
    <description></description>
  </entry>
  <entry id="latitude">
    <canonical_units>degree_north</canonical_units>
    <grib></grib>
    <amip></amip>
    <description></description>
  </entry>
  <entry id="longitude">
    <canonical_units>degree_east</canonical_units>
    <grib></grib>
    <amip></amip>
    <description></description>
  </entry>
</standard_name_table>
